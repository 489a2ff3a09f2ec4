"""Fixtures shared by the test files."""
import json

import pytest
import torch


@pytest.fixture
def one_thread():
    """torch on one thread for the test (training tests share 2 cores), restored after."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def single_threaded():
    """torch and the reference's numba kernels on one thread for a module, restored after:
    on 2 busy cores (the test run shares them with Lava's processes) a thread pool waits
    on threads that are not scheduled, which costs far more than the small tests' work."""
    import numba
    threads, numba_threads = torch.get_num_threads(), numba.get_num_threads()
    torch.set_num_threads(1)
    numba.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
    numba.set_num_threads(numba_threads)


def _activate(model, frames) -> None:
    """Makes an untrained tiny PLIF model fire in every layer and predict input-dependent
    classes (in place, deterministic): every conv layer's BN gain ×3 with BN bias 0.85·θ (a
    membrane resting just below threshold, so that the sparse spikes from the layer before
    push it over), fusion weights ×10 with bias 0.8·θ, and a readout without bias whose
    weights have the mean fusion spike-count vector over ``frames`` projected out, so that
    the class scores follow how each recording's fusion activity differs from the mean
    rather than a pattern common to all recordings."""
    with torch.no_grad():
        for layer in [model.common, *model.ventral, *model.dorsal]:
            layer.bn.weight.mul_(3.0)
            layer.bn.bias.fill_(0.85 * float(layer.neuron.theta))
        model.fusion.linear.weight.mul_(10.0)
        model.fusion.linear.bias.fill_(0.8 * float(model.fusion.threshold))
        counts = []
        hook = model.fusion.register_forward_hook(lambda m, i, o: counts.append(o.sum(0)))
        model(frames.float())
        hook.remove()
        mean = counts[0].mean(0)
        assert float(mean.sum()) > 0, "fusion layer silent"
        w = model.readout.linear.weight
        w.sub_(torch.outer(w @ mean, mean) / (mean @ mean))
        model.readout.linear.bias.zero_()


def _float_activity(model, frames, lengths):
    """Spikes per PLIF layer and each recording's mean-membrane argmax at its last step
    (float model)."""
    spikes = {}
    hooks = [m.register_forward_hook(lambda m, i, o, name=name: spikes.__setitem__(name, int((o != 0).sum())))
             for name, m in model.named_modules() if name.endswith(".plif")]
    with torch.no_grad():
        v = model(frames.float())
    for h in hooks:
        h.remove()
    total = v.cumsum(0)
    return spikes, [int(total[int(n) - 1, b].argmax()) for b, n in enumerate(lengths)]


#: what :func:`active_tiny_model` must show on its 12 test recordings, well below what it
#: has (measured: sparsest layer 810 spikes in the float model, 771 in the integer one; 9
#: float and 7 integer distinct final classes)
MIN_LAYER_SPIKES, MIN_CLASSES = 100, 4


@pytest.fixture(scope="module")
def active_tiny_model(tmp_path_factory, single_threaded):
    """A small synthetic dataset under ``root/data`` and an untrained tiny model for it made
    active by :func:`_activate`, saved as ``root/run/model.pt``; one per test module, which
    runs single-threaded. ``(root, data, model_path, model, encoding)``; what was measured
    is in ``root/activity.json``.

    Checked here, on the whole test split (12 recordings): every PLIF layer of the float
    model and every LIF node of its integer network (8 bits, percentile 100, run on the
    integer reference) emits at least :data:`MIN_LAYER_SPIKES` spikes, and the final
    predictions take at least :data:`MIN_CLASSES` distinct values in both, so that a
    regression that nearly silences the model or collapses it onto one class fails here."""
    from eevact.eventdata.dataset import EventDataset, collate_padded, read_meta
    from eevact.eventdata.events import Encoding
    from eevact.eventdata.synth import generate
    from eevact.quantize.convert import quantize_checkpoint
    from eevact.quantize.ir import LIF
    from eevact.sim.reference import run_reference
    from eevact.train.network import TwoStreamNet, preset_config, save_checkpoint

    root = tmp_path_factory.mktemp("tiny-model")
    data = generate(root / "data", seed=3, n_subjects=2, test_subjects=1, repeats=1,
                    duration_us=(400_000, 500_000))
    meta = read_meta(data)
    encoding = Encoding.from_dict(meta["encoding"])
    torch.manual_seed(0)
    config = preset_config("tiny").replace(n_classes=len(meta["class_names"]),
                                           input_size=encoding.frame_shape[1:])
    model = TwoStreamNet(config).eval()
    frames, _, lengths = collate_padded(list(EventDataset(data, "test", encoding)))
    _activate(model, frames)
    model_path = save_checkpoint(root / "run" / "model.pt", model, config, meta["class_names"],
                                 encoding.to_dict(), {"seed": 0})

    float_spikes, float_predicted = _float_activity(model, frames, lengths)
    assert len(float_spikes) == 10 and min(float_spikes.values()) >= MIN_LAYER_SPIKES, float_spikes
    assert len(set(float_predicted)) >= MIN_CLASSES, float_predicted
    net, _ = quantize_checkpoint(model_path)
    result = run_reference(net, frames, record=True)
    lifs = [n for n, node in net.nodes.items() if isinstance(node, LIF)]
    spikes = {n: int((result.trace[n]["s"] != 0).sum()) for n in lifs}
    assert len(spikes) == 10 and min(spikes.values()) >= MIN_LAYER_SPIKES, spikes
    S = result.readout["S"]
    predicted = [int(S[int(n) - 1, b].argmax()) for b, n in enumerate(lengths)]
    assert len(set(predicted)) >= MIN_CLASSES, predicted
    (root / "activity.json").write_text(json.dumps(
        {"float_spikes": float_spikes, "float_predicted": float_predicted,
         "spikes": spikes, "predicted": predicted}, indent=1))
    return root, data, model_path, model, encoding
