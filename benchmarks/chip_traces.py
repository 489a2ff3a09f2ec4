"""lava-dl's Loihi 2 chip traces of PilotNet LIF against eevact's integer reference (issue 20).

lava-dl 0.6.0's wheel ships, beside ``test_hdf5_nx.py::test_pilotnet_lif`` (a test that
runs on a Loihi 2 board), the chip's traces of that run in
``tests/lava/lib/dl/netx/gts/pilotnet_lif/``: ``network.net``, ``image.npy`` (the sample,
fed as the input layer's ``bias_mant``), ``input.npy`` (the input layer's spikes) and, per
layer, ``<layer>.npy`` (spikes), ``<layer>-u.npy``, ``<layer>-v.npy``. The test builds
``hdf5.Network(net_config, reset_interval=16)`` (``reset_offset`` 0, no ``skip_layers``),
sets ``net.in_layer.neuron.bias_mant.init = image.npy`` (``bias_exp`` 6), runs
``num_steps = 15`` steps and compares one layer's ``u`` after them with
``ground_truth[..., num_steps − 1]``: trace index ``i`` is the state after step ``i``
(eevact counts steps from 0, Lava from 1).

This script imports the network with ``eevact import-netx`` (with and without netx's reset
flags), drives it as the chip run was driven (:func:`eevact.deploy.netx_import.with_input_bias`
with ``image.npy`` on zero counts), runs the integer reference for every recorded step
and compares every layer's ``u``, ``v`` and spikes at every step with the chip's, under
several conventions (which reset schedule, what a probe reports on a spike step, a
one-step probe shift). It also checks each chip trace against the chip's own spikes of
the layer below (teacher forcing, no whole-network run): ``u[t] = 64·(W·s_below[t − 1])``
and ``v[t] = decay(v[t − 1]) + u[t] + (bias << 6)``; where that breaks, the steps that need
a state reset are read off the traces directly.

Everything runs in the reference and in small numpy re-implementations of one LIF step
written here (nothing in ``sim/`` changes). Writes ``OUT/chip_traces.json``; prints the
tables. CPU light: one thread, about 10 s.

    .venv/bin/python benchmarks/chip_traces.py --out docs/results/chip-traces
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
GTS = Path("tests/lava/lib/dl/netx/gts/pilotnet_lif")
#: netx layer -> (chip file stem, netx block k, eevact IR node)
LAYERS = [("input", 0, "layer0"), ("conv-0", 1, "layer1"), ("conv-1", 2, "layer2"),
          ("conv-2", 3, "layer3"), ("conv-3", 4, "layer4"), ("conv-4", 5, "layer5"),
          ("fc-0", 6, "layer7"), ("fc-1", 7, "layer8"), ("fc-2", 8, "layer9"),
          ("fc-3", 9, "layer10")]
#: the chip test's reset_interval (test_pilotnet_lif: reset_interval=steps_per_sample=16)
NETX_INTERVAL = 16
#: what a chip probe reports as v on a spike step (measured below; refDelay 1 in every layer)
CHIP_SPIKE_V = 128
DECAY_SHIFT, ACT_SHIFT, V_LIMIT = 12, 6, 2 ** 23 - 1


# --- the chip's files --------------------------------------------------------------------

def chip_file(gts: Path, stem: str) -> tuple[np.ndarray, dict]:
    """One chip trace in eevact's layout ``(T, C, H, W)`` / ``(T, N)``, int64, and what the
    file is: Lava's ``(x, y, c, t)`` = ``(W, H, C, T)`` for conv/input layers, ``(N, T)``
    for dense ones; the last axis is time, index ``i`` the state after step ``i``."""
    raw = np.load(gts / f"{stem}.npy")
    info = {"shape": list(raw.shape), "dtype": str(raw.dtype), "steps": int(raw.shape[-1])}
    if raw.ndim == 4:
        arr = raw.transpose(3, 2, 1, 0)                  # (W, H, C, T) -> (T, C, H, W)
        info["to_eevact"] = "transpose(3, 2, 1, 0): (W, H, C, T) -> (T, C, H, W)"
    else:
        arr = raw.T                                      # (N, T) -> (T, N)
        info["to_eevact"] = "transpose: (N, T) -> (T, N)"
    if raw.dtype.kind == "f" and not np.all(raw == np.rint(raw)):
        raise SystemExit(f"{stem}.npy holds non-integers")
    return arr.astype(np.int64), info


def load_chip(gts: Path) -> tuple[dict, dict]:
    chip, layout = {}, {}
    for stem, _, _ in LAYERS:
        spikes = "fc-3-s" if stem == "fc-3" else stem   # fc-3's spikes are fc-3-s.npy
        names = {"s": spikes} if stem == "input" else {"u": f"{stem}-u", "v": f"{stem}-v",
                                                          "s": spikes}
        chip[stem] = {}
        for var, f in names.items():
            chip[stem][var], layout[f + ".npy"] = chip_file(gts, f)
    for f in ("input-s", "image"):
        raw = np.load(gts / f"{f}.npy")
        layout[f + ".npy"] = {"shape": list(raw.shape), "dtype": str(raw.dtype)}
    layout["image.npy"]["to_eevact"] = "transpose(2, 1, 0): (W, H, C) -> (C, H, W), the bias_mant"
    layout["input-s.npy"]["note"] = ("not a chip trace: Lava's own input layer "
                                     "(see teacher_forced.input)")
    return chip, layout


# --- the reference --------------------------------------------------------------------------

def import_net(net_file: Path, workdir: Path, interval: int | None):
    """``eevact import-netx`` (the command itself), then the artifact it wrote."""
    from eevact.deploy.artifact import read_artifact

    out = workdir / f"net-{interval or 'none'}.h5"
    cmd = [sys.executable, "-m", "eevact", "import-netx", str(net_file), "--out", str(out)]
    if interval is not None:
        cmd += ["--reset-interval", str(interval), "--reset-offset", "0"]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    shown = ["import-netx", f"{GTS}/network.net", "--out", out.name] + cmd[7:]
    return read_artifact(out), shown


def run(net, image: np.ndarray, steps: int) -> dict:
    """The reference on the bias-driven copy, every node recorded: int64 numpy
    ``(T, *shape)`` per node and variable (one recording)."""
    import torch

    from eevact.deploy.netx_import import with_input_bias
    from eevact.sim.reference import run_reference

    biased = with_input_bias(net, image.transpose(2, 1, 0))
    shape = tuple(biased.nodes[biased.input_name].shape)
    res = run_reference(biased, torch.zeros((steps, 1) + shape, dtype=torch.int64), record=True)
    return {name: {k: v[:, 0].numpy() for k, v in d.items()} for name, d in res.trace.items()}


def lif_params(net, name: str, shape: tuple[int, ...]) -> tuple[np.ndarray, int, int]:
    node = net.nodes[name]
    b = np.asarray(node.bias_mant, dtype=np.int64)
    if b.ndim == 1 and len(shape) == 3:
        b = b.reshape(-1, 1, 1)
    return b << int(node.bias_exp), 4096 - int(node.dv), int(node.vth) << ACT_SHIFT


def decay(x: np.ndarray, keep: int) -> np.ndarray:
    return np.sign(x) * ((np.abs(x) * keep) >> DECAY_SHIFT)


def v_hat(net, trace: dict) -> dict:
    """Per IR LIF: the value that crossed the threshold on a spike step (``v̂``, before the
    reset to 0), recomputed from the trace: ``clip(decay(v_start) + u + bias)`` where
    ``v_start`` is the state the step began from (0 after a periodic reset)."""
    from eevact.quantize.ir import resets_after

    out = {}
    for _, _, name in LAYERS:
        u, v = trace[name]["u"], trace[name]["v"]
        bias, keep, _ = lif_params(net, name, u.shape[1:])
        start = np.concatenate([np.zeros_like(v[:1]), v[:-1]])
        after = resets_after(net.nodes[name], 0, v.shape[0])
        if after is not None:
            start[1:][after[:-1]] = 0
        out[name] = np.clip(decay(start, keep) + u + bias, -V_LIMIT, V_LIMIT)
    return out


# --- comparing ------------------------------------------------------------------------------

def compare(ref: dict, chip: dict, *, spike_v=None, vhat=None, shift: int = 0) -> dict:
    """Per chip layer and variable: per-step equal fractions and mismatch counts of the chip
    trace at index ``i`` against the reference at step ``i + shift``. ``spike_v``: a probe
    that reports this constant as ``v`` on spike steps (None: the CPU model's 0);
    ``vhat``: report the pre-reset value instead."""
    layers, eq_all, tot_all, eq_c, tot_c = {}, 0, 0, 0, 0
    for stem, _, name in LAYERS:
        layers[stem] = {}
        for var, g in chip[stem].items():
            r = ref[name][var]
            if var == "v" and spike_v is not None:
                r = np.where(ref[name]["s"] > 0, spike_v, r)
            if var == "v" and vhat is not None:
                r = np.where(ref[name]["s"] > 0, vhat[name], r)
            steps = [i for i in range(g.shape[0]) if 0 <= i + shift < r.shape[0]]
            bad = [int((g[i] != r[i + shift]).sum()) for i in steps]
            n = int(np.prod(g.shape[1:]))
            eq, tot = sum(n - b for b in bad), n * len(steps)
            layers[stem][var] = {
                "fraction": round(eq / tot, 6), "equal": eq, "values": tot,
                "mismatch_per_step": bad, "neurons": n,
                "first_bad_step": next((i for i, b in zip(steps, bad) if b), None)}
            eq_all, tot_all = eq_all + eq, tot_all + tot
            if stem != "fc-3":
                eq_c, tot_c = eq_c + eq, tot_c + tot
    return {"layers": layers,
            "all": {"equal": eq_all, "values": tot_all, "fraction": round(eq_all / tot_all, 6)},
            "all_but_fc3": {"equal": eq_c, "values": tot_c, "fraction": round(eq_c / tot_c, 6)}}


def schedule(k: int, period: int | None, steps: int) -> list[int]:
    """Steps ``t ≥ 1`` that start from a zeroed state for block ``k``: ``t ≡ k (mod period)``
    (netx's LIFReset with ``reset_interval = 16``: period 16; the chip: 17)."""
    if period is None:
        return []
    return [t for t in range(1, steps) if t % period == k % period]


def teacher_forced(net, chip: dict, image: np.ndarray) -> dict:
    """Each chip trace against the chip's own spikes of the layer below, one step at a time."""
    import torch

    from eevact.quantize.ir import Conv
    from eevact.sim.reference import conv_all_steps, dense_all_steps

    out = {}
    # the input layer: no u, v on file; its spikes from image.npy as bias, u = 0
    bias = image.transpose(2, 1, 0).astype(np.int64) << 6
    T = chip["input"]["s"].shape[0]

    def input_spikes(starts):
        v, s = np.zeros_like(bias), []
        for t in range(T):
            if t in starts:
                v = np.zeros_like(v)
            v = decay(v, 4096 - int(net.nodes["layer0"].dv)) + bias
            fired = v > (int(net.nodes["layer0"].vth) << ACT_SHIFT)
            v = np.where(fired, 0, v)
            s.append(fired.astype(np.int64))
        return np.stack(s)

    lava_s = np.load(GTS_DIR / "input-s.npy").transpose(3, 2, 1, 0).astype(np.int64)
    inp = {}
    for label, starts in (("none", []), ("period16", schedule(0, 16, T)),
                          ("period17", schedule(0, 17, T)), ("both16and17", [16, 17])):
        s = input_spikes(set(starts))
        inp[label] = {"starts_from_zero": starts,
                      "chip_input_mismatch_per_step": [int((s[t] != chip["input"]["s"][t]).sum())
                                                       for t in range(T)],
                      "input-s_mismatch_per_step": [int((s[t] != lava_s[t]).sum())
                                                    for t in range(T)]}
    out["input"] = inp

    for i in range(1, len(LAYERS)):
        stem, k, name = LAYERS[i]
        below = chip[LAYERS[i - 1][0]]["s"]
        syn = net.nodes[name + ".synapse"]
        s = torch.from_numpy(below)[:, None]
        if isinstance(syn, Conv):
            a = conv_all_steps(s, syn)[:, 0].numpy()
        else:
            a = dense_all_steps(s.reshape(s.shape[0], 1, -1), syn)[:, 0].numpy()
        u, v, sp = chip[stem]["u"], chip[stem]["v"], chip[stem]["s"]
        T = u.shape[0]
        if a.shape[0] < T:  # fc-3 has one more step than fc-2: its last input is unknown
            a = np.concatenate([a, np.zeros((T - a.shape[0],) + a.shape[1:], np.int64)])
        bias, keep, vth = lif_params(net, name, u.shape[1:])
        res = {"u_mismatch_per_step": [int((u[t] != a[t] << ACT_SHIFT).sum()) for t in range(T)]}

        def step(vprev, t):
            vn = np.clip(decay(vprev, keep) + u[t] + bias, -V_LIMIT, V_LIMIT)
            return vn, vn > vth

        # per step: from the chip's v[t-1] (a spike step's reading taken as 0, or as read),
        # or from 0; what the probe reports on a spike step: 128, 0 or v̂
        cont, cont_asread, zero, s_bad = [], [], [], []
        rep_128 = rep_0 = rep_hat = spikes = 0
        for t in range(T):
            prev = np.zeros_like(v[0]) if t == 0 else np.where(sp[t - 1] > 0, 0, v[t - 1])
            prev_read = np.zeros_like(v[0]) if t == 0 else v[t - 1]
            vn, fired = step(prev, t)
            cont.append(int((np.where(fired, CHIP_SPIKE_V, vn) != v[t]).sum()))
            s_bad.append(int((fired != (sp[t] > 0)).sum()))
            vr, fr = step(prev_read, t)
            cont_asread.append(int((np.where(fr, CHIP_SPIKE_V, vr) != v[t]).sum()))
            vz, fz = step(np.zeros_like(prev), t)
            zero.append(int((np.where(fz, CHIP_SPIKE_V, vz) != v[t]).sum()))
            m = sp[t] > 0
            spikes += int(m.sum())
            rep_128 += int((v[t][m] == CHIP_SPIKE_V).sum())
            rep_0 += int((v[t][m] == 0).sum())
            rep_hat += int((v[t][m] == vn[m]).sum())
        need = [t for t in range(T) if cont[t] and not zero[t]]

        def under(starts):  # v mismatches, all steps, when exactly `starts` begin from 0
            return int(sum(zero[t] if t in starts else cont[t] for t in range(T)))

        res.update({
            "v_mismatch_by_schedule": {
                "none": under([]), "period16": under(schedule(k, 16, T)),
                "period17": under(schedule(k, 17, T))},
            "v_mismatch_if_next_state_is_reported_v": int(sum(cont_asread)) - int(sum(
                cont_asread[t] for t in schedule(k, 17, T))) + int(sum(
                zero[t] for t in schedule(k, 17, T))),
            "v_mismatch_continuing_per_step": cont,
            "v_mismatch_continuing_from_reported_v_per_step": cont_asread,
            "v_mismatch_from_zero_per_step": zero,
            "s_mismatch_continuing_per_step": s_bad,
            "steps_that_start_from_zero": need,
            "unexplained_steps": [t for t in range(T) if cont[t] and zero[t]],
            "netx_lava_schedule_period16": schedule(k, 16, T),
            "chip_schedule_period17": schedule(k, 17, T),
            "spike_steps": spikes, "chip_v_on_spike_steps": {
                "equals_128": rep_128, "equals_0": rep_0, "equals_v_hat": rep_hat}})
        out[stem] = res
    return out


def fc3_detail(chip: dict, trace17: dict) -> dict:
    a = trace17["layer10.synapse"]["a"][:, 0] << ACT_SHIFT
    return {"steps": int(chip["fc-3"]["u"].shape[0]),
            "chip_u": chip["fc-3"]["u"][:, 0].tolist(), "chip_v": chip["fc-3"]["v"][:, 0].tolist(),
            "expected_u_64_W_s_fc2_chip": a.tolist(),
            "reference_v": trace17["layer10"]["v"][:, 0].tolist(),
            "chip_fc2_spikes_per_step": chip["fc-2"]["s"].sum(1).tolist()}


def table(title: str, cmp: dict) -> str:
    lines = [f"## {title}: all {cmp['all']['fraction']:.4%}, all but fc-3 "
             f"{cmp['all_but_fc3']['fraction']:.4%}",
             f"{'layer':8} {'u':>9} {'v':>9} {'s':>9}  first bad step (u/v/s)"]
    for stem, d in cmp["layers"].items():
        cells = [f"{d[x]['fraction']:9.4%}" if x in d else f"{'—':>9}" for x in "uvs"]
        first = "/".join(str(d[x]["first_bad_step"]) if x in d else "—" for x in "uvs")
        lines.append(f"{stem:8} {' '.join(cells)}  {first}")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs/results/chip-traces",
                        help="folder for chip_traces.json")
    parser.add_argument("--gts", type=Path, default=None,
                        help="lava-dl's gts/pilotnet_lif folder (default: the venv's wheel)")
    args = parser.parse_args(argv)

    import torch
    torch.set_num_threads(1)
    global GTS_DIR
    GTS_DIR = args.gts or Path(sysconfig.get_paths()["purelib"]) / GTS
    chip, layout = load_chip(GTS_DIR)
    image = np.load(GTS_DIR / "image.npy").astype(np.int64)
    steps = max(c["s"].shape[0] for c in chip.values())   # 25 (fc-3's files), others 24

    runs, commands, traces = {}, {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for interval in (None, NETX_INTERVAL, NETX_INTERVAL + 1):
            net, cmd = import_net(GTS_DIR / "network.net", Path(tmp), interval)
            commands[str(interval)] = "eevact " + " ".join(cmd)
            traces[interval] = (net, run(net, image, steps))
    net16, tr16 = traces[NETX_INTERVAL]
    net17, tr17 = traces[NETX_INTERVAL + 1]
    vh17 = v_hat(net17, tr17)
    variants = [
        ("no_reset", "import-netx without reset flags; probe v = 0 on spike steps (Lava CPU)",
         traces[None][1], {}),
        ("netx16", "import-netx --reset-interval 16 --reset-offset 0 (the chip test's "
         "hdf5.Network(reset_interval=16) as netx on Lava runs it: LIFReset, period 16); "
         "probe v = 0 on spike steps", tr16, {}),
        ("netx16_probe128", "as netx16, probe v = 128 on spike steps", tr16,
         {"spike_v": CHIP_SPIKE_V}),
        ("period17", "import-netx --reset-interval 17 --reset-offset 0 (the chip's observed "
         "schedule); probe v = 0 on spike steps", tr17, {}),
        ("period17_probe_vhat", "period 17; probe v = v̂ (the pre-reset value) on spike steps",
         tr17, {"vhat": vh17}),
        ("chip", "period 17; probe v = 128 on spike steps (the derived chip convention)", tr17,
         {"spike_v": CHIP_SPIKE_V}),
        ("chip_probe_shift_minus1", "as chip, chip index i against reference step i − 1", tr17,
         {"spike_v": CHIP_SPIKE_V, "shift": -1}),
        ("chip_probe_shift_plus1", "as chip, chip index i against reference step i + 1", tr17,
         {"spike_v": CHIP_SPIKE_V, "shift": 1}),
    ]
    for key, desc, tr, kw in variants:
        runs[key] = {"description": desc, **compare(tr, chip, **kw)}
        print(table(f"{key} ({desc})", runs[key]), "\n")

    tf = teacher_forced(net16, chip, image)
    print("## teacher forced (each layer from the chip's spikes of the layer below)")
    print("input layer (spikes from image.npy as bias): chip input.npy mismatches, "
          "input-s.npy mismatches")
    for label, d in tf["input"].items():
        print(f"  starts from 0 at {d['starts_from_zero']}: chip {sum(d['chip_input_mismatch_per_step'])}"
              f", input-s {sum(d['input-s_mismatch_per_step'])}")
    for stem, d in tf.items():
        if stem == "input":
            continue
        print(f"{stem:7} u bad {sum(d['u_mismatch_per_step']):3} at "
              f"{[t for t, b in enumerate(d['u_mismatch_per_step']) if b]}; v starts from 0 at "
              f"{d['steps_that_start_from_zero']} (period 16: {d['netx_lava_schedule_period16']},"
              f" period 17: {d['chip_schedule_period17']}); unexplained {d['unexplained_steps']};"
              f" spike-step v: {d['chip_v_on_spike_steps']} of {d['spike_steps']}")
        print(f"        v mismatches by schedule {d['v_mismatch_by_schedule']}; period 17 but "
              f"the next state = the reported 128: {d['v_mismatch_if_next_state_is_reported_v']}")

    payload = {
        "command": ".venv/bin/python benchmarks/chip_traces.py --out docs/results/chip-traces",
        "gts": str(GTS), "source": "lava-dl 0.6.0 wheel",
        "chip_run": {"test": "test_hdf5_nx.py::test_pilotnet_lif",
                     "network": "hdf5.Network(net_config, reset_interval=16) (reset_offset 0, "
                                "no skip_layers, all 10 neuron layers)",
                     "input": "net.in_layer.neuron.bias_mant.init = image.npy (bias_exp 6), "
                              "no input spikes", "steps_in_test": 15,
                     "assertion": "layers[8].neuron.u after 15 steps == fc-1-u.npy[..., 14]"},
        "imports": commands, "layout": layout, "steps_run": steps,
        "runs": runs, "teacher_forced": tf, "fc3": fc3_detail(chip, tr17),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "chip_traces.json").write_text(json.dumps(payload, indent=1) + "\n")
    print(f"wrote {args.out / 'chip_traces.json'}")
    return 0


GTS_DIR = Path()

if __name__ == "__main__":
    raise SystemExit(main())
