"""Every variant of the model family, trained, through the whole pipeline: ``export-lava`` →
``eevact verify --fast`` on Lava's CPU simulator against the reference.

The PLIF net trains here for 3 epochs on 300-ms crops of the synthetic benchmark (seeded:
the same model every run on one machine), so that training → export → verify runs end to
end; the other five are the trained tiny models committed in
``docs/results/integer-tiny/models`` (16 epochs on the same benchmark), which have a trained
network's weights and batch-norm statistics without a minute of training each. One test
recording then runs long enough for every layer of the variant to fire repeatedly: 200 steps
for the committed PLIF + EGU / EGRU nets (their sparsest layer fires 256-266 times in 200
steps, counted by the reference), 400 for the adLIF nets (the committed adLIF's dorsal.2
fires once in its first 200 steps) and for the PLIF trained here for 3 epochs only. The check is verify's own verdict: every value of every node bit-exact, the fast
(unrecorded) reference's readout bit-exact, and no silent spiking node.
"""
from pathlib import Path
import json

import pytest

from eevact.cli import export_lava_main, main

VARIANTS = {
    "plif": {},
    "plif+egu": {"fusion_unit": "egu"},
    "plif+egru": {"fusion_unit": "egru"},
    "adlif": {"neuron": "adlif"},
    "adlif+egu": {"neuron": "adlif", "fusion_unit": "egu"},
    "adlif+egru": {"neuron": "adlif", "fusion_unit": "egru"},
}
#: steps verified per variant (module docstring)
STEPS = {"plif": 400, "plif+egu": 200, "plif+egru": 200, "adlif": 400, "adlif+egu": 400,
         "adlif+egru": 400}
#: the committed trained model of each variant but the one trained here
COMMITTED = {"plif+egu": "8df6dc83", "plif+egru": "ac179ecf", "adlif": "71dc10a5",
             "adlif+egu": "ee77e351", "adlif+egru": "c36712fc"}
MODELS = Path(__file__).parents[1] / "docs/results/integer-tiny/models"


@pytest.fixture(scope="module")
def benchmark(tmp_path_factory):
    from eevact.eventdata.synth import generate
    return generate(tmp_path_factory.mktemp("synth") / "data", seed=0)


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_trained_variant_verifies_bit_exact_with_every_node_active(variant, benchmark, tmp_path,
                                                                   single_threaded):
    import torch

    from eevact.train.training import train_model

    torch.set_num_threads(2)
    if variant in COMMITTED:
        model = next(MODELS.glob(f"{COMMITTED[variant]}*/model.pt"))
        spec = json.loads((model.parent / "spec.json").read_text())["network"]
        assert all(spec[k] == v for k, v in VARIANTS[variant].items()), spec  # the right variant
    else:
        model = train_model(benchmark, preset="tiny", out_dir=tmp_path / "run", seed=0, epochs=3,
                            crop_ms=300, network=VARIANTS[variant], progress=False,
                            log=lambda s: None)
    assert export_lava_main([str(model), "--out", str(tmp_path / "net.h5")]) == 0
    code = main(["verify", str(tmp_path / "net.h5"), "--data", str(benchmark), "--samples", "1",
                 "--steps", str(STEPS[variant]), "--json", str(tmp_path / "verify.json"), "--fast"])
    report = json.loads((tmp_path / "verify.json").read_text())
    assert report["bit_exact"] and report["mismatches"] == 0, report["first_divergence"]
    assert report["fast"]["bit_exact"] and report["fast"]["values_compared"] > 0
    assert report["silent_nodes"] == [], report["silent_nodes"]
    assert report["passed"] and code == 0
    spiking = [n for n, a in report["activity"].items() if a["spiking"]]
    unit = {"plif": "lif", "adlif": "adlif"}[variant.split("+")[0]]
    assert f"common.{unit}" in spiking and f"ventral.3.{unit}" in spiking
    fusion = variant.split("+")[1] if "+" in variant else unit
    assert f"fusion.{fusion}" in spiking
    assert all(report["activity"][n]["events"] > 0 for n in spiking)
    assert report["values_compared"] > 100_000
