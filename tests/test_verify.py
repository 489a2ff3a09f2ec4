"""The comparator, Lava failures surfacing with the child traceback, and the sim CLI."""
import contextlib
import csv
import json
import multiprocessing
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from eevact.cli import main
from eevact.deploy.artifact import write_artifact
from eevact.deploy.graph import build_lava_graph
from eevact.quantize.ir import Conv, Dense, Flatten, Input, IntNetwork, LIF, LIReadout
from eevact.sim.cli import _verdict, trigger_events
from eevact.sim.lava_runner import LavaRunError, run_graph
from eevact.sim.reference import run_reference
from eevact.sim.verify import compare_traces, silent_nodes, trace_activity
from eevact.sim.lava_runner import fit_steps
from eevact.eventdata.dataset import EventDataset
from eevact.eventdata.events import Encoding
from eevact.eventdata.events import make_events

ENCODING = {"sensor_size": [8, 8], "crop_size": [8, 8], "downsample": 2, "bin_us": 1000,
            "max_count": 3}


def small_net() -> IntNetwork:
    """input 2×4×4 → conv 3×3 → LIF → flatten → dense → readout (3 classes)."""
    rng = np.random.default_rng(3)
    nodes = {
        "input": Input((2, 4, 4), max_count=3),
        "conv": Conv(rng.integers(-20, 60, (3, 2, 3, 3)), (1, 1), (1, 1), (2, 4, 4), (3, 4, 4)),
        "lif": LIF((3, 4, 4), du=4095, dv=800, vth=60, bias_mant=np.array([4, 0, -4])),
        "flat": Flatten((3, 4, 4)),
        "dense": Dense(rng.integers(-100, 100, (3, 48))),
        "readout": LIReadout(3, np.array([200, 300, 400]), np.array([0, 10, -10]),
                             vth_early=20, vth_mean=500),
    }
    names = list(nodes)
    return IntNetwork(nodes=nodes, edges=list(zip(names, names[1:])), dt_us=1000,
                      class_names=["left", "right", "still"], encoding=dict(ENCODING))


def _frames(steps=10, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 4, (steps, 2, 4, 4)) * (rng.random((steps, 2, 4, 4)) < 0.4)


def _live_processes(field: int, value: int) -> set[int]:
    """Live processes whose /proc/<pid>/stat field (after the name: 0 state, 1 parent pid,
    2 process group) equals ``value``; psutil-free, zombies left out (they have ended, and
    this machine's init does not reap orphans promptly)."""
    out = set()
    for pid in os.listdir("/proc"):
        if pid.isdigit():
            try:
                with open(f"/proc/{pid}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[field]) == value and fields[0] != "Z":
                out.add(int(pid))
    return out


def _children() -> set[int]:
    """Live child processes of this process."""
    return _live_processes(1, os.getpid())


# --- compare_traces --------------------------------------------------------------------

@pytest.fixture(scope="module")
def reference_trace():
    net = small_net()
    ref = run_reference(net, torch.from_numpy(_frames())[:, None], record=True)
    return net, ref.trace


def _copy(trace):
    return {n: {k: v.clone() for k, v in d.items()} for n, d in trace.items()}


def test_identical_traces_are_bit_exact(reference_trace):
    net, trace = reference_trace
    result = compare_traces(trace, _copy(trace), net.topological_order())
    total = sum(v.numel() for d in trace.values() for v in d.values())
    assert result == {"bit_exact": True, "values_compared": total, "mismatches": 0,
                      "first_divergence": None, "per_node": result["per_node"]}
    assert result["per_node"]["lif"] == {"values_compared": 3 * 10 * 48, "mismatches": 0,
                                         "by_var": {"u": 0, "v": 0, "s": 0}}


def test_first_divergence_is_earliest_step_then_topological_order(reference_trace):
    net, trace = reference_trace
    lava = _copy(trace)
    lava["readout"]["S"][2, 0, 1] += 1        # step 2, last node
    lava["conv"]["a"][5, 0, 2, 3, 1] -= 7     # step 5, early node
    lava["dense"]["a"][2, 0, 0] += 1          # step 2, before the readout: the first
    lava["lif"]["v"][2, 0, 1, 0, 3] += 5      # step 2, before dense: the very first
    result = compare_traces(trace, lava, net.topological_order())
    assert not result["bit_exact"] and result["mismatches"] == 4
    assert result["first_divergence"] == {
        "node": "lif", "var": "v", "step": 2, "index": [0, 1, 0, 3],
        "reference": int(trace["lif"]["v"][2, 0, 1, 0, 3]),
        "lava": int(trace["lif"]["v"][2, 0, 1, 0, 3]) + 5}
    assert result["per_node"]["conv"]["mismatches"] == 1
    assert result["per_node"]["readout"]["by_var"] == {"v": 0, "S": 1, "early": 0, "mean": 0}
    # without an explicit order, the reference trace's (topological) order is used
    assert compare_traces(trace, lava)["first_divergence"]["node"] == "lif"


def test_missing_or_reshaped_variables_count_as_mismatches(reference_trace):
    net, trace = reference_trace
    lava = _copy(trace)
    del lava["lif"]["u"]
    lava["dense"]["a"] = lava["dense"]["a"][:-1]
    result = compare_traces(trace, lava, net.topological_order())
    assert result["mismatches"] == trace["lif"]["u"].numel() + trace["dense"]["a"].numel()
    d = result["first_divergence"]
    assert (d["node"], d["var"], d["step"], d["index"]) == ("lif", "u", 0, None)
    assert d["reason"] == "missing in the Lava trace"
    report = {**result, "samples": 1, "steps": 10, "lava_steps_per_s": 1.0,
              "reference_steps_per_s": 1.0, "first_divergence": {"sample": 0, **d}}
    assert _verdict(report) == (
        f"MISMATCH: {result['mismatches']} of {result['values_compared']} values differ over "
        f"1 recording(s) × 10 steps; first at sample 0, node 'lif' var 'u': missing in the Lava "
        f"trace")


# --- activity -------------------------------------------------------------------------

def test_trace_activity_counts_events_active_steps_and_triggers_by_hand():
    T, B = 3, 2
    z = lambda *shape: np.zeros((T, B) + shape, dtype=np.int64)  # noqa: E731
    inp, a, s, e, early, mean = z(2), z(4), z(2, 2), z(3), z(2), z(2)
    inp[0, 0, 1] = 2; inp[2, 1, 0] = 1; inp[2, 1, 1] = 3   # 3 events; (t, b) = (0,0), (2,1)
    a[1, 0] = [5, -1, 0, 0]                                 # 2 events in 1 step
    s[1, 1, 0, 1] = s[2, 1, 1, 1] = s[2, 0, 0, 0] = 1       # 3 spikes over 3 (t, b) pairs
    e[0, 1, 2] = -7                                         # a graded event counts too
    early[2, 0] = [1, 1]; mean[1, 0, 0] = mean[2, 1, 1] = 1 # 2 early + 2 mean events
    trace = {"input": {"s": inp}, "conv": {"a": a}, "lif": {"u": z(2, 2) + 9, "v": z(2, 2) + 9, "s": s},
             "quiet": {"u": z(2) + 5, "s": z(2)}, "egru": {"c": z(3) + 1, "e": e},
             "readout": {"v": z(2) + 3, "S": z(2) + 3, "early": early, "mean": mean}}
    act = trace_activity(trace, inputs=["input"])
    assert list(act) == list(trace)
    expect = {"input": (["s"], 3, 2, False), "conv": (["a"], 2, 1, False),
              "lif": (["s"], 3, 3, True), "quiet": (["s"], 0, 0, True),
              "egru": (["e"], 1, 1, True), "readout": (["early", "mean"], 4, 3, False)}
    for node, (vars_, events, active, spiking) in expect.items():
        assert act[node]["output_vars"] == vars_ and act[node]["events"] == events, node
        assert act[node]["active_steps"] == active and act[node]["steps"] == T * B, node
        assert act[node]["active_step_fraction"] == pytest.approx(active / 6), node
        assert act[node]["spiking"] is spiking, node
    assert act["readout"]["triggers"] == {"early": 2, "mean": 2}
    assert "triggers" not in act["lif"]
    assert silent_nodes(act) == ["quiet"]
    # the same input counted as a neuron when it is not named as the input: still not silent
    assert trace_activity(trace)["input"]["spiking"] is True


# --- Lava failures ---------------------------------------------------------------------

def _bad_readout_decay(graph):
    # A Var changed after building (as .set() could): only our ProcessModel sees it. It
    # fails before sending, so the processes waiting for its output block (Lava would hang).
    graph.readout.dv.init = np.array([200, 5000, 400])
    return ("deploy/readout/models.py",
            "ValueError: LIReadout dv outside [0, 4095] (min 200, max 5000)")


def _bad_dense_exponent(graph):
    # Lava's Dense sends first and fails in the shift after it: nothing blocks, and Lava's
    # runtime service reports the error itself.
    graph.processes["dense"][0].proc_params.overwrite("weight_exp", 0.5)
    return ("lava/proc/dense/models.py", "TypeError: ufunc 'left_shift' not supported")


@pytest.mark.parametrize("break_it", [_bad_readout_decay, _bad_dense_exponent])
def test_a_failing_process_model_raises_with_its_traceback_and_leaves_no_process(break_it):
    before = _children()
    graph = build_lava_graph(small_net(), _frames(steps=6))
    where, what = break_it(graph)
    with pytest.raises(LavaRunError) as info:
        run_graph(graph)
    message = str(info.value)
    assert message.startswith("1 Lava process(es) failed:\nTraceback (most recent call last)")
    assert where in message and what in message
    assert not multiprocessing.active_children()
    assert _children() <= before | _resource_tracker()


def test_probes_short_of_their_steps_raise_naming_them(monkeypatch):
    """wait_for_run waits for every probe to hold ``expected`` values (the last arrive after
    DONE) and, past its safety bound, raises naming each short probe and its counts instead
    of returning short. Six steps run, seven expected: the bound is lowered to 1 s."""
    from lava.magma.core.run_conditions import RunSteps

    from eevact.sim import lava_runner
    from eevact.sim.lava_runner import Probe, simulator_cfg, supervised, wait_for_run

    monkeypatch.setattr(lava_runner, "DELIVERY_BOUND_S", 1.0)
    before = _children()
    graph = build_lava_graph(small_net(), _frames(steps=6))
    proc = graph.readout
    probes = {("readout", "v"): [Probe(proc.v, "readout.v")],
              ("dense", "a"): [Probe(graph.processes["dense"][0].a_out)]}
    with pytest.raises(LavaRunError) as info:
        with supervised(proc, probes) as (signals, finished):
            proc.create_runtime(run_cfg=simulator_cfg())
            proc.run(condition=RunSteps(num_steps=6, blocking=False))
            wait_for_run(proc.runtime, [ps[0] for ps in probes.values()], signals.check,
                         expected=7)
            finished()
    dense = graph.processes["dense"][0].name  # the default label: Lava's process name
    assert str(info.value) == (
        "the run ended, but 2 Lava probe(s) still lacked values 1 s later: readout.v "
        f"delivered 6 of 7 steps, {dense}.a_out delivered 6 of 7 steps")
    assert not multiprocessing.active_children()
    assert _children() <= before | _resource_tracker()


def _resource_tracker() -> set[int]:
    # Python's multiprocessing resource tracker (started once for shared memory, lives as
    # long as this interpreter) is not a Lava process.
    out = set()
    for pid in _children():
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            if b"resource_tracker" in f.read():
                out.add(pid)
    return out


# --- CLI -------------------------------------------------------------------------------

def test_trigger_events_are_onsets_with_times():
    fired = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [1, 0]])
    assert trigger_events(fired, dt_us=2000) == [
        {"class": 0, "step": 1, "time_s": 0.004}, {"class": 1, "step": 2, "time_s": 0.006},
        {"class": 0, "step": 4, "time_s": 0.01}]


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """An artifact of :func:`small_net` and a dataset folder encoding to its input."""
    root = tmp_path_factory.mktemp("sim_cli")
    artifact = write_artifact(root / "net.h5", small_net(), report=None)
    data = root / "data"
    data.mkdir()
    rng = np.random.default_rng(5)
    rows = []
    for i in range(3):
        n, last = 300, 11_999 - 1000 * i  # recording i spans 12 - i bins of 1 ms
        t = np.sort(np.concatenate([[0, last], rng.integers(0, last, n - 2)]))
        events = make_events(rng.integers(0, 8, n), rng.integers(0, 8, n), t, rng.random(n) < 0.5)
        np.save(data / f"rec{i}.npy", events)
        rows.append((f"rec{i}.npy", i % 3, f"s{i}", "test"))
    with open(data / "index.csv", "w", newline="") as f:
        csv.writer(f).writerows([("path", "label", "subject", "split"), *rows])
    (data / "dataset.json").write_text(json.dumps(
        {"sensor_size": [8, 8], "class_names": ["left", "right", "still"], "encoding": ENCODING}))
    return root, artifact, data


def test_verify_cli_is_bit_exact_and_writes_the_report(workspace, capsys):
    root, artifact, data = workspace
    out = root / "verify.json"
    code = main(["verify", str(artifact), "--data", str(data), "--samples", "2",
                 "--steps", "8", "--json", str(out)])
    assert code == 0
    report = json.loads(out.read_text())
    assert report["bit_exact"] and report["mismatches"] == 0
    # 2 recordings × 8 steps × (32 input + 48 conv + 3·48 LIF + 3 dense + 4·3 readout)
    assert report["values_compared"] == 2 * 8 * (32 + 48 + 144 + 3 + 12)
    assert report["samples"] == 2 and report["steps"] == 8
    assert report["nodes"] == ["input", "conv", "lif", "dense", "readout"]
    assert report["lava_steps_per_s"] > 0 and report["reference_steps_per_s"] > 0
    out_text = capsys.readouterr().out
    assert out_text.startswith("bit-exact: ")
    # activity, counted here from the reference run on the same 2 recordings × 8 steps
    frames = _workspace_frames(data, samples=2, steps=8)
    ref = run_reference(small_net(), torch.from_numpy(frames), record=True)
    for node, var in (("input", "s"), ("conv", "a"), ("lif", "s"), ("dense", "a")):
        x = ref.trace[node][var].numpy()
        assert report["activity"][node]["events"] == int(np.count_nonzero(x)) > 0, node
        active = x.reshape(8, 2, -1).any(axis=2)
        assert report["activity"][node]["active_step_fraction"] == pytest.approx(active.mean())
    triggers = {k: int(np.count_nonzero(ref.readout[k].numpy())) for k in ("early", "mean")}
    assert report["activity"]["readout"]["triggers"] == triggers
    assert triggers["early"] > 0 and triggers["mean"] > 0
    assert [n for n, a in report["activity"].items() if a["spiking"]] == ["lif"]
    assert report["silent_nodes"] == [] and not report["silent_failed"] and report["passed"]
    assert report["fast"] is None and "activity: 1 of 1 spiking node(s) fired" in out_text


def _workspace_frames(data, samples: int, steps: int) -> np.ndarray:
    """The first ``samples`` recordings of the workspace's test split, fitted to ``steps``,
    stacked ``(steps, samples, 2, 4, 4)`` (what verify runs)."""
    dataset = EventDataset(data, "test", Encoding.from_dict(ENCODING))
    return np.stack([fit_steps(np.asarray(dataset[i][0]), steps) for i in range(samples)], axis=1)


def test_a_silent_lif_fails_verify_unless_allowed(workspace, capsys):
    root, _, data = workspace
    net = small_net()
    net.nodes["conv"].weight[...] = 0       # the LIF's bias alone keeps v below vth: silent
    artifact = write_artifact(root / "silent.h5", net, report=None)
    out = root / "silent.json"
    argv = ["verify", str(artifact), "--data", str(data), "--samples", "1", "--steps", "6",
            "--json", str(out)]
    assert main(argv) == 1
    report = json.loads(out.read_text())
    assert report["bit_exact"] and report["mismatches"] == 0 and report["values_compared"] > 0
    assert report["silent_nodes"] == ["lif"] and report["silent_failed"] and not report["passed"]
    assert report["activity"]["lif"]["events"] == 0 and report["activity"]["input"]["events"] > 0
    printed = capsys.readouterr().out
    assert "SILENT: 1 spiking node(s) never fired: lif -> FAILED" in printed
    assert main(argv + ["--allow-silent"]) == 0
    report = json.loads(out.read_text())
    assert report["silent_nodes"] == ["lif"] and report["allow_silent"]
    assert not report["silent_failed"] and report["passed"]
    assert "lif -> allowed (--allow-silent)" in capsys.readouterr().out


def test_verify_fast_compares_the_unrecorded_reference_readout(workspace, monkeypatch, capsys):
    root, artifact, data = workspace
    out = root / "fast.json"
    argv = ["verify", str(artifact), "--data", str(data), "--samples", "2", "--steps", "8",
            "--fast", "--json", str(out)]
    assert main(argv) == 0
    report = json.loads(out.read_text())
    # 2 recordings × 8 steps × 4 readout vars × 3 classes
    assert report["fast"] == {"bit_exact": True, "values_compared": 2 * 8 * 4 * 3,
                              "mismatches": 0, "first_divergence": None,
                              "by_var": {"v": 0, "S": 0, "early": 0, "mean": 0}}
    assert "fast path: 192 readout values equal" in capsys.readouterr().out
    # the fast path is really what is compared: one wrong S there (and only there) fails
    import eevact.sim.reference as reference
    real = reference.run_reference

    def broken(net, frames, *, record=False, **kw):
        result = real(net, frames, record=record, **kw)
        if not record:
            result.readout["S"] = result.readout["S"].clone()
            result.readout["S"][3, 1, 2] += 1
        return result

    monkeypatch.setattr(reference, "run_reference", broken)
    assert main(argv) == 1
    report = json.loads(out.read_text())
    assert report["bit_exact"] and report["mismatches"] == 0 and not report["passed"]
    assert report["fast"]["mismatches"] == 1 and report["fast"]["by_var"]["S"] == 1
    d = report["fast"]["first_divergence"]
    assert (d["sample"], d["var"], d["step"], d["index"]) == (1, "S", 3, [0, 2])
    assert d["lava"] == d["reference"] - 1
    assert "fast path MISMATCH: 1 of 192" in capsys.readouterr().out


def test_simulate_gives_the_same_predictions_on_both_backends(workspace):
    root, artifact, data = workspace
    results = {}
    for backend in ("reference", "lava"):
        out = root / f"sim_{backend}.json"
        assert main(["simulate", str(artifact), "--data", str(data), "--backend", backend,
                     "--out", str(out)]) == 0
        results[backend] = json.loads(out.read_text())
    ref, lava = results["reference"]["recordings"], results["lava"]["recordings"]
    assert ref == lava and len(ref) == 3
    assert [r["steps"] for r in ref] == [12, 11, 10]  # each recording's own length
    for r in ref:
        assert len(r["predicted"]) == r["steps"] and r["final"] == r["predicted"][-1]
    assert any(r["early_events"] for r in ref) and any(r["mean_events"] for r in ref)


@pytest.mark.parametrize("argv, message", [
    (["verify", "{root}/missing.h5", "--data", "{data}", "--samples", "1", "--steps", "4",
      "--json", "{root}/o.json"], "missing.h5"),
    (["verify", "{artifact}", "--data", "{root}/nowhere", "--samples", "1", "--steps", "4",
      "--json", "{root}/o.json"], "nowhere"),
    (["verify", "{artifact}", "--data", "{data}", "--samples", "0", "--steps", "4",
      "--json", "{root}/o.json"], "--samples"),
    (["verify", "{artifact}", "--data", "{data}", "--samples", "1", "--steps", "-3",
      "--json", "{root}/o.json"], "--steps"),
    (["simulate", "{root}/missing.h5", "--data", "{data}", "--backend", "lava",
      "--out", "{root}/o.json"], "missing.h5"),
])
def test_bad_input_exits_2_with_a_one_line_reason(workspace, capsys, argv, message):
    root, artifact, data = workspace
    argv = [a.format(root=root, artifact=artifact, data=data) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("eevact: error: ") and message in err and "\n" not in err
    assert not (root / "o.json").exists()


# --- interrupting a Lava run ---------------------------------------------------------------

#: One state of verify's progress bar (tqdm, on stderr whether or not the run is interrupted).
_PROGRESS = re.compile(r"lava: +\d+%\|[^|]*\| \d+/\d+ \[[^\]]*\]")


def _group(pgid: int) -> set[int]:
    """Live processes of process group ``pgid``."""
    return _live_processes(2, pgid)


#: ``eevact`` with one line added: the Lava runner's stepping event (its first values of a
#: run have arrived) printed on stdout, which verify itself writes only at the end.
_EEVACT_SAYING_STEPPING = (
    "import sys\n"
    "from eevact.sim import lava_runner\n"
    "lava_runner.STEPPING_OBSERVERS.append(lambda: print('stepping', flush=True))\n"
    "from eevact.cli import main\n"
    "sys.exit(main(sys.argv[1:]))\n")


def _wait_for_line(pipe, line: str, bound_s: float = 120.0) -> None:
    """Reads ``pipe`` until it has delivered ``line``; fails if it closes first (the process
    ended) or, as a safety bound only, after ``bound_s``."""
    import selectors
    seen, deadline = b"", time.monotonic() + bound_s
    with selectors.DefaultSelector() as sel:
        sel.register(pipe, selectors.EVENT_READ)
        while line.encode() not in seen.splitlines():
            left = deadline - time.monotonic()
            assert left > 0, f"no line {line!r} within {bound_s} s: {seen!r}"
            if sel.select(timeout=left):
                chunk = os.read(pipe.fileno(), 4096)
                assert chunk, f"the pipe closed before the line {line!r}: {seen!r}"
                seen += chunk


def _wait_until_gone(pgid: int, bound_s: float = 120.0) -> set[int]:
    """Waits for process group ``pgid`` to empty (the resource tracker ends once its pipe
    closes); returns what is left after ``bound_s``, a safety bound only."""
    deadline = time.monotonic() + bound_s
    while (left := _group(pgid)) and time.monotonic() < deadline:
        time.sleep(0.05)
    return left


@pytest.mark.parametrize("signum, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)],
                         ids=["SIGINT", "SIGTERM"])
def test_interrupted_verify_prints_one_line_and_leaves_nothing(workspace, tmp_path, signum, code):
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) or SIGTERM to the
    group while Lava is stepping (the runner's stepping event, waited for on a pipe): exit
    130 / 143, the one line ``eevact: interrupted`` and no child's traceback on stderr, no
    process of the group left, no report file."""
    root, artifact, data = workspace
    out = tmp_path / "report.json"
    with open(tmp_path / "stderr", "wb") as err:
        proc = subprocess.Popen(
            [sys.executable, "-c", _EEVACT_SAYING_STEPPING, "verify", str(artifact),
             "--data", str(data), "--samples", "3", "--steps", "5000", "--json", str(out)],
            stdout=subprocess.PIPE, stderr=err, start_new_session=True,
            # a shell's background job inherits SIGINT ignored; a terminal's has it default
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        _wait_for_line(proc.stdout, "stepping")
        # stepping: every simulator process has started (measured: 23 in the group, with
        # the probes' shared-memory managers), so the signal reaches a running simulation
        assert len(_group(proc.pid)) >= 10
        os.killpg(proc.pid, signum)
        returncode = proc.wait(timeout=120)
        left = _wait_until_gone(proc.pid)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
    stderr = (tmp_path / "stderr").read_text()
    assert returncode == code, stderr
    assert left == set()
    assert stderr.endswith("eevact: interrupted\n"), stderr
    lines = [part for part in re.split(r"[\r\n]", stderr) if part and not _PROGRESS.fullmatch(part)]
    assert lines == ["eevact: interrupted"], stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["stderr"]  # no report, no temporary
