"""Accuracy against quantization: what each width and each layer costs, measured.

For a float ``model.pt`` the report evaluates the float model and the bit-exact integer
reference of the model quantized at every point of a grid of widths
(:class:`~eevact.quantize.widths.Widths`, quantized in memory exactly as ``export-lava`` does
with the same flags) on the test split, every recording from its start. The grid is a set of
*sweeps*, each varying one quantity with every other at its Loihi 2 value (the *baseline*:
8-bit weights at percentile 100, 12-bit decays, 17-bit thresholds, 24-bit states)::

    weights      B × P for B in --weight-bits, P in --percentiles
    decays       every 12-bit decay rounded to its D leading bits, D in --decay-bits
    thresholds   threshold mantissas of T bits, T in --threshold-bits
    layers       one layer at a time at --layer-bits, every other at 8 bits

A point two sweeps share (the baseline is in all of them) is evaluated once. Each row: Top-1,
3 and 5 at the table times 0.3/0.6/1.0/1.5/2.0 s within the longest recording and at the
end; ``top1_at_reference`` (at the last table time reached); the agreement with the float
model over all (recording, step) pairs (:func:`eevact.early.evaluate.prediction_agreement`,
aligned by the pipeline latency); SynOps; the quantizer's statistics (weights clipped,
relative weight errors, scale-capped layers, warnings). The baseline row, and with
``observe="all"`` every row, also carries ``observed``: per node, what the test split made
happen inside (:mod:`eevact.sim.observe`: saturations and wraps counted exactly, event
rates, SynOps next to the float model's per layer).

An exported network (``FILE.h5`` of ``export-lava`` or ``import-netx``) has no float model to
quantize again: its report (``mode = "artifact"``) has no float row, and every grid point
narrows the artifact's own integers (:func:`eevact.quantize.narrow.narrow_network`); the
baseline is the artifact itself, the reference that ``agreement`` (at the same step) and
``narrowest`` compare with, and the per-layer sensitivity names its synapse nodes.

Each integer row quantized from the float model also carries ``weight_epsilon``, per layer
the relative RMS error ``ε_l`` its rounding put on the weights, and ``noise_floor``: the
float model's agreement with copies of itself whose weights carry random noise of exactly
that size (:mod:`eevact.analysis.noise_floor`, ``noise_seeds`` seeds from ``seed`` and the row's
label; mean and minimum), so that a row's disagreement is read against what any
perturbation of its size causes; the report's ``noise_floor`` adds the floor at one ε for
every layer (:data:`~eevact.analysis.noise_floor.CURVE_EPSILONS`). ``noise_seeds = 0``, an
artifact report (no float model) and the fine-tuned rows (their weights moved by training,
not rounding) have none.

``narrowest`` gives, per sweep of widths, the narrowest width at which Top-1 at the
reference time stays within 1 point of the float model's at that width and every wider one
(the weights sweep takes each width's best percentile): read from the widest width down, the
first width more than a point away ends the search, even where a narrower one is closer
again; ``None`` where even the widest one is more than a point away. A drop of exactly one
point is within it.

The grid's points run in order or over ``jobs`` processes; each finished point is kept in
``OUT/.report-partial/`` so that an interrupted report resumes where it stopped (the folder
is checked against the model's SHA-256, the dataset's files, the readout and the eevact
version, and removed when the report is complete; a report that finds kept points it
cannot use, or is run ``fresh``, says so in one line on stderr and recomputes every point).
Results do not depend on ``jobs``, on resuming, or on ``batch_size``: every number is an
integer computation or a float model evaluated in the same order (the noise floor's copies
run at the float row's batch size, so that a copy equal to the model gives its scores bit
for bit). The outputs
(:mod:`eevact.analysis.report_render`) are written only when every row is computed, each
atomically, ``report.json`` last.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

from eevact.errors import InputError
from eevact.paths import check_output_dir, recorded_path
from eevact.quantize.widths import Widths

REPORT_FORMAT = "eevact-report/2"
PARTIAL_DIR = ".report-partial"
#: The sweeps of widths, in report order (``layers`` is the per-layer sensitivity).
WIDTH_SWEEPS = ("weights", "decays", "thresholds", "states")
OBSERVE_CHOICES = ("baseline", "all", "none")
#: What one integer row keeps of each layer's :class:`~eevact.quantize.convert.LayerReport`.
LAYER_FIELDS = ("scale", "weight_mantissa_max", "weights_total", "weights_clipped",
                "weight_rel_error_max", "weight_rel_error_mean", "threshold_rel_error",
                "scale_capped_by_threshold")
#: Top-1 within this many points of the float model counts as "kept" (``narrowest``).
KEPT_POINTS = 1.0
#: Top-1 is a fraction k/n of n recordings, so a drop is a multiple of 100/n points; less than
#: this beyond :data:`KEPT_POINTS` is float rounding, not a recording:
#: 100·(0.50 − 0.49) = 1.0000000000000009.
ROUNDING_POINTS = 1e-9


@dataclass(frozen=True)
class Grid:
    """The report's sweeps (module docstring); ``layer_bits = None`` skips the per-layer
    sensitivity, an empty tuple a sweep of widths."""
    weight_bits: tuple[int, ...] = (8, 7, 6, 5, 4, 3, 2)
    percentiles: tuple[float, ...] = (100.0, 99.9)
    decay_bits: tuple[int, ...] = (12, 10, 8, 6)
    threshold_bits: tuple[int, ...] = (12, 10, 8, 6)
    state_bits: tuple[int, ...] = (20, 16)
    layer_bits: int | None = 4

    def check(self) -> "Grid":
        """Every value checked by :meth:`Widths.of` (InputError naming it), each axis without
        repeats, at least one weight width and percentile."""
        for axis in ("weight_bits", "percentiles", "decay_bits", "threshold_bits", "state_bits"):
            values = getattr(self, axis)
            if len(set(values)) != len(values):
                raise InputError(f"the grid lists a value twice: {axis.replace('_', ' ')} "
                                 f"{list(values)}")
        if not self.weight_bits or not self.percentiles:
            raise InputError("the quantization grid is empty: give at least one weight bit "
                             "width and one percentile")
        for b in self.weight_bits:
            for p in self.percentiles:
                Widths.of(weight_bits=b, weight_percentile=p)
        for d in self.decay_bits:
            Widths.of(decay_bits=d)
        for t in self.threshold_bits:
            Widths.of(threshold_bits=t)
        for w in self.state_bits:
            Widths.of(state_bits=w)
        if self.layer_bits is not None:
            Widths.of(weight_bits=self.layer_bits)
        return self

    def to_dict(self) -> dict:
        return {"weight_bits": list(self.weight_bits), "percentiles": list(self.percentiles),
                "decay_bits": list(self.decay_bits), "threshold_bits": list(self.threshold_bits),
                "state_bits": list(self.state_bits),
                "layer_bits": self.layer_bits}


def grid_points(grid: Grid, layers: list[str]) -> list[tuple[Widths, list[str]]]:
    """``[(widths, sweeps it belongs to)]``: the baseline first, then each sweep's points in
    the order given, every distinct point once."""
    points: dict[Widths, list[str]] = {}

    def add(widths: Widths, sweep: str) -> None:
        sweeps = points.setdefault(widths, [])
        if sweep not in sweeps:
            sweeps.append(sweep)

    add(Widths(), "baseline")
    for sweep in (*WIDTH_SWEEPS, "layers"):  # the baseline is the widest point of every sweep
        add(Widths(), sweep)
    for b in grid.weight_bits:
        for p in grid.percentiles:
            add(Widths.of(weight_bits=b, weight_percentile=p), "weights")
    for d in grid.decay_bits:
        add(Widths.of(decay_bits=d), "decays")
    for t in grid.threshold_bits:
        add(Widths.of(threshold_bits=t), "thresholds")
    for w in grid.state_bits:
        add(Widths.of(state_bits=w), "states")
    if grid.layer_bits is not None:
        for layer in layers:
            add(Widths.of(layer_weight_bits={layer: grid.layer_bits}), "layers")
    return list(points.items())


def quantization_summary(qreport) -> dict:
    """The quantization columns of an integer row from a
    :class:`~eevact.quantize.convert.QuantReport`."""
    layers = {name: {f: getattr(r, f) for f in LAYER_FIELDS} for name, r in qreport.layers.items()}
    return quantization_columns(layers, qreport.weights_clipped, qreport.biases_saturated,
                                qreport.warnings)


def quantization_columns(layers: dict[str, dict], weights_clipped: int, biases_saturated: int,
                         warnings) -> dict:
    """The quantization columns of an integer row: ``layers`` maps each layer to its
    :data:`LAYER_FIELDS` (from the quantizer, or from :func:`eevact.quantize.narrow.narrow_network`)."""
    return {
        "weights_clipped": int(weights_clipped),
        "weights_total": int(sum(r["weights_total"] for r in layers.values())),
        "biases_saturated": int(biases_saturated),
        "weight_rel_error_max": max((float(r["weight_rel_error_max"]) for r in layers.values()),
                                    default=0.0),
        "weight_rel_error_mean": (sum(float(r["weight_rel_error_mean"]) for r in layers.values())
                                  / len(layers) if layers else 0.0),
        "scale_capped_layers": [name for name, r in layers.items() if r["scale_capped_by_threshold"]],
        "layers": layers,
        "warnings": list(warnings),
    }


def reference_key(evaluation: dict) -> str | None:
    """The last table time (key of ``table``) the evaluation reached, ``None`` if none."""
    keys = list(evaluation["table"])
    return keys[-1] if keys else None


def make_row(evaluation: dict, widths: Widths | None = None, sweeps=(), quantization: dict | None = None,
             label: str | None = None) -> dict:
    """One row from an early-recognition report (the float model's for ``widths = None``)."""
    key = reference_key(evaluation)
    row = {
        "label": label or ("float" if widths is None else widths.label()),
        "backend": evaluation["backend"],
        "sweeps": list(sweeps),
        "widths": None if widths is None else widths.to_dict(),
        "weight_bits": None if widths is None else widths.weight_bits,
        "percentile": None if widths is None else widths.weight_percentile,
        "table": evaluation["table"],
        "final": evaluation["final"],
        "top1_at_reference": evaluation["table"][key]["1"] if key is not None else evaluation["final"]["1"],
        "params": evaluation["params"],
        "synops": {k: float(evaluation["synops"][k]) for k in ("macs", "acs")},
        "pipeline_latency_steps": evaluation["info"].get("pipeline_latency_steps", 0),
        "agreement": (evaluation.get("agreement") or {}).get("agreement"),
        "topk": {k: [round(a, 6) for a in curve] for k, curve in evaluation["topk"].items()},
        "observed": evaluation.get("observed"),
        # filled in by run_report for the rows quantized from the float model
        "weight_epsilon": None,
        "noise_floor": None,
    }
    if widths is None:
        row["float_synops_layers"] = (evaluation.get("synops") or {}).get("layers")
    empty = {"weights_clipped": None, "weights_total": None, "biases_saturated": None,
             "weight_rel_error_max": None, "weight_rel_error_mean": None,
             "scale_capped_layers": [], "layers": {}, "warnings": []}
    row.update(quantization if quantization is not None else empty)
    return row


def narrowest(rows: list[dict], float_top1: float, sweep: str, axis: str) -> int | None:
    """The narrowest ``axis`` width of ``sweep`` whose Top-1 at the reference time, and that of
    every wider width, is within :data:`KEPT_POINTS` of ``float_top1`` (module docstring).

    ``rows``: report rows (``sweeps``, ``widths``, ``top1_at_reference`` as a fraction);
    those of other sweeps, and the float row (``widths`` ``None``), are ignored. Several rows
    of one width (the weights sweep's percentiles) count by their best Top-1. A threshold
    width ``None`` (each unit's own, 17-bit vth) counts as 17. The widths are read from the
    widest down and the first one with ``100·(float_top1 − top1) > KEPT_POINTS`` ends the
    search."""
    best: dict[int, float] = {}
    for r in rows:
        if sweep in r["sweeps"] and r["widths"] is not None:
            width = r["widths"][axis]
            width = 17 if width is None else width  # thresholds: None is the 17-bit vth
            best[width] = max(best.get(width, -1.0), r["top1_at_reference"])
    kept = None
    for width in sorted(best, reverse=True):
        if 100 * (float_top1 - best[width]) > KEPT_POINTS + ROUNDING_POINTS:
            break
        kept = width
    return kept


# --- evaluation of grid points (in this process or in workers) -----------------------------

_CONTEXT: dict = {}


def _set_context(model: str, data_dir: str, data_format: str, readout: str, batch_size: int,
                 float_scores, device: str, threads: int | None) -> None:
    """The state every grid point needs (a worker's initializer; the main process calls it
    too, so both evaluate a point with the same code)."""
    if threads is not None:
        import numba
        import torch

        torch.set_num_threads(threads)
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    _CONTEXT.update(model=model, data_dir=data_dir, data_format=data_format, readout=readout,
                    batch_size=batch_size, float_scores=float_scores, device=device, dataset=None,
                    artifact=None, float_model=None)


def _worker_context(*args) -> None:
    """A worker's initializer: Ctrl-C and SIGTERM are the main process's to handle (a
    terminal sends them to every process of the group), then :func:`_set_context`."""
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    _set_context(*args)


def _stop_pool(pool) -> None:
    """Cancels the points not started and kills the workers (they ignore SIGTERM), so that
    an interrupted report stops at once instead of finishing the grid first. Python 3.11's
    ProcessPoolExecutor has no public handle on its workers: ``_processes`` it is."""
    pool.shutdown(wait=False, cancel_futures=True)
    for process in list((pool._processes or {}).values()):
        process.kill()
    pool.shutdown(wait=True)


def is_artifact(path) -> bool:
    """Whether the report's MODEL is an exported integer network (the artifact mode)."""
    from eevact.sim.evaluate_cli import ARTIFACT_SUFFIXES
    return Path(path).suffix in ARTIFACT_SUFFIXES


def _network_at(widths: Widths, model: str | None = None):
    """``(IntNetwork, quantization columns)`` of the report's model (or ``model``) at
    ``widths``: quantized from the float model, or an artifact's integers narrowed
    (:mod:`eevact.quantize.narrow`)."""
    from eevact import __version__
    from eevact.quantize.convert import quantize_checkpoint
    from eevact.quantize.narrow import narrow_network

    c = _CONTEXT
    if model is None and is_artifact(c["model"]):
        if c["artifact"] is None:
            from eevact.deploy.artifact import read_artifact
            c["artifact"] = read_artifact(Path(c["model"]))
        net, layers, warnings = narrow_network(c["artifact"], widths)
        return net, quantization_columns(layers, sum(r["weights_clipped"] for r in layers.values()),
                                         0, warnings)
    net, qreport = quantize_checkpoint(model or c["model"], widths=widths,
                                       provenance={"created_by": f"eevact {__version__} report"})
    return net, quantization_summary(qreport)


def _evaluate_point(widths_dict: dict, sweeps: list[str], observe: bool,
                    model: str | None = None, label: str | None = None,
                    scores_out: dict | None = None) -> dict:
    """One integer row: quantize (or narrow) at the widths, score on the test split (module
    docstring); ``model``: another checkpoint than the report's (a fine-tuned one);
    ``scores_out`` receives the row's scores (:func:`~eevact.sim.evaluate_cli.score_network`)."""
    from eevact.sim.evaluate_cli import open_test_split, score_network

    c = _CONTEXT
    widths = Widths.from_dict(widths_dict)
    net, quantization = _network_at(widths, model)
    if c["dataset"] is None:
        c["dataset"] = open_test_split(net, Path(c["data_dir"]), c["data_format"], source=c["model"])
    evaluation = score_network(net, c["dataset"], c["batch_size"], readout=c["readout"],
                               progress=False, float_scores=c["float_scores"], observe=observe,
                               device=c["device"], scores_out=scores_out,
                               info={"model": recorded_path(c["model"]), "data": recorded_path(c["data_dir"]),
                                     "widths": widths.to_dict()})
    row = make_row(evaluation, widths, sweeps, quantization, label=label)
    row["model"] = None if model is None else recorded_path(model)
    return row


def _floor_point(row: str, epsilon: dict, seeds: int, seed: int) -> dict:
    """The noise floor of one row (or of one ε of the curve): the float model's agreement
    with its copies under weight noise of sizes ``epsilon`` (:func:`eevact.analysis.noise_floor.floor`),
    on the float row's recordings, batch size and readout."""
    from eevact.analysis import noise_floor

    c = _CONTEXT
    if c["float_model"] is None:
        c["float_model"] = noise_floor.open_float(c["model"], c["data_dir"], c["data_format"])
    model, dataset = c["float_model"]
    return noise_floor.floor(model, dataset, c["float_scores"], epsilon, seed=seed, row=row,
                             seeds=seeds, batch_size=c["batch_size"], readout=c["readout"])


# --- resuming ------------------------------------------------------------------------------

def _finetuned_models(paths, base_net) -> list[tuple[Path, Widths]]:
    """``[(path, the widths it was fine-tuned for)]``; InputError for a model that is no
    fine-tuned checkpoint or was built for other classes."""
    from eevact.quantize.widths import checkpoint_widths
    from eevact.train.network import load_checkpoint

    out = []
    for path in paths:
        path = Path(path)
        _, checkpoint = load_checkpoint(path)
        widths = checkpoint_widths(checkpoint)
        if widths is None:
            raise InputError(f"--finetuned {path} was not written by 'eevact finetune' "
                             "(its metadata names no fine-tuning widths)")
        if list(checkpoint["class_names"]) != list(base_net.class_names):
            raise InputError(f"--finetuned {path} has classes {checkpoint['class_names']}, the "
                             f"report's model {base_net.class_names}")
        out.append((path, widths))
    return out


def data_fingerprint(data_dir: Path, skip: Path | None = None) -> str:
    """SHA-256 over the relative path, size and modification time of every file below
    ``data_dir``: a changed dataset does not reuse another one's finished points. ``skip``: a
    folder left out, the report's own partial folder (its files change as points finish, so
    with ``--out`` inside the dataset a resumed report would otherwise never match)."""
    skip = None if skip is None else Path(skip).resolve()
    digest = hashlib.sha256()
    for root, dirs, files in os.walk(data_dir):
        dirs[:] = sorted(d for d in dirs if skip is None or (Path(root) / d).resolve() != skip)
        for name in sorted(files):
            path = Path(root) / name
            st = path.stat()
            digest.update(f"{path.relative_to(data_dir)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return digest.hexdigest()


#: What each manifest entry of :class:`_Partial` stands for, in its one-line notice.
MANIFEST_NAMES = {"model_sha256": "the model", "data": "the dataset", "format": "the data format",
                  "readout": "the readout", "eevact": "the eevact version"}


class _Partial:
    """``OUT/.report-partial``: one JSON file per finished point, under a manifest that names
    what they were computed from; a different manifest (another model, dataset, readout or
    version), or ``fresh``, empties the folder first and says so on stderr in one line when it
    held finished points."""

    def __init__(self, out_dir: Path, manifest: dict, fresh: bool):
        self.dir = out_dir / PARTIAL_DIR
        old = self.dir / "manifest.json"
        if self.dir.exists():
            why = "--fresh" if fresh else self._changed(old, manifest)
            if why is not None:
                kept = sum(p.name != old.name for p in self.dir.glob("*.json"))
                if kept:
                    print(f"report: {why}: the {kept} finished point(s) kept in {self.dir} are "
                          "discarded and every point is recomputed", file=sys.stderr)
                shutil.rmtree(self.dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        from eevact.atomic import write_text
        write_text(old, json.dumps(manifest, indent=1))

    @staticmethod
    def _changed(path: Path, manifest: dict) -> str | None:
        """Why the kept points cannot be used (``None``: they can)."""
        try:
            kept = json.loads(path.read_text())
        except (OSError, ValueError):
            return "their manifest is missing or unreadable"
        if kept == manifest:
            return None
        changed = [MANIFEST_NAMES.get(k, k) for k in manifest if kept.get(k) != manifest[k]]
        return " and ".join(changed or ["the manifest"]) + " changed since they were computed"

    def _path(self, key: dict) -> Path:
        name = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]
        return self.dir / f"{name}.json"

    def get(self, key: dict) -> dict | None:
        path = self._path(key)
        return json.loads(path.read_text()) if path.is_file() else None

    def put(self, key: dict, value: dict) -> None:
        from eevact.atomic import write_text
        write_text(self._path(key), json.dumps(value))

    def remove(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)


# --- the whole report ----------------------------------------------------------------------

def run_report(model: str | Path, data_dir: str | Path, out_dir: str | Path, *,
               grid: Grid = Grid(), readout: str = "mean", batch_size: int = 16,
               data_format: str = "folder", observe: str = "baseline", jobs: int = 1,
               fresh: bool = False, progress: bool = True, finetuned=(), device: str = "cpu",
               noise_seeds: int | None = None, seed: int = 0) -> dict:
    """The whole report (module docstring): evaluates, then writes
    :data:`eevact.analysis.report_render.OUTPUTS` into ``out_dir``; returns the ``report.json`` dict.

    Rows: the float model first, then :func:`grid_points`. For an exported ``.h5`` (the
    artifact mode: an ``export-lava`` or ``import-netx`` network without its float model) the
    rows are the grid's points only, each the artifact's integers narrowed
    (:mod:`eevact.quantize.narrow`), the baseline being the artifact itself and the reference
    that ``agreement`` and ``narrowest`` compare with. ``observe``: ``"baseline"``
    (default), ``"all"`` or ``"none"``: which integer rows also count what happened inside.
    ``jobs``: processes evaluating grid points (1: this one). ``fresh``: ignore finished
    points of an interrupted run. ``finetuned``: models written by ``eevact finetune`` from
    this one; each adds the report model at the fine-tuned widths (sweep ``before``, if the
    grid lacks that point), the fine-tuned model there (``after``) and the fine-tuned float
    model (``after-float``): the before/after comparison. ``noise_seeds``: seeds of each
    row's noise floor (default :data:`~eevact.analysis.noise_floor.DEFAULT_NOISE_SEEDS`, 0: no
    floor; ignored for an artifact, which has no float model); ``seed``: the report's seed,
    from which every floor's noise is drawn (:func:`eevact.analysis.noise_floor.noise_seed`).
    """
    import torch
    from tqdm import tqdm

    from eevact import __version__
    from eevact.early.evaluate import TABLE_TIMES_S
    from eevact.quantize.convert import quantize_checkpoint, sha256_of
    from eevact.sim.evaluate_cli import READOUT_CHOICES, open_test_split
    from eevact.analysis.report_render import OUTPUTS, write_outputs
    from eevact.analysis import noise_floor
    from eevact.train.float_eval import evaluate_checkpoint
    from eevact.train.network import load_checkpoint

    model, data_dir, out_dir = Path(model), Path(data_dir), Path(out_dir)
    noise_seeds = noise_floor.DEFAULT_NOISE_SEEDS if noise_seeds is None else noise_seeds
    if isinstance(noise_seeds, bool) or not isinstance(noise_seeds, int) or noise_seeds < 0:
        raise InputError(f"noise seeds must be an integer ≥ 0, got {noise_seeds!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InputError(f"seed must be an integer ≥ 0, got {seed!r}")
    if readout not in READOUT_CHOICES:
        raise InputError(f"unknown readout {readout!r} (choose from {', '.join(READOUT_CHOICES)})")
    if observe not in OBSERVE_CHOICES:
        raise InputError(f"unknown observe choice {observe!r} (choose from {', '.join(OBSERVE_CHOICES)})")
    if batch_size < 1:
        raise InputError(f"batch size must be positive, got {batch_size}")
    if jobs < 1:
        raise InputError(f"jobs must be positive, got {jobs}")
    grid = grid.check()
    artifact = is_artifact(model)
    if artifact and finetuned:
        raise InputError(f"{model} is an exported integer network: a before/after fine-tuning "
                         "comparison needs the float model.pt it was exported from")
    if not model.is_file():
        raise InputError(f"model file not found: {model}")
    check_output_dir(out_dir, "--out", files=OUTPUTS)

    # the model quantizes (or the artifact reads) and the dataset fits it before anything runs
    _set_context(str(model), str(data_dir), data_format, readout, batch_size, None, str(device),
                 threads=None)
    if artifact:
        from eevact.quantize.narrow import synapse_layers
        base_net, _ = _network_at(Widths())
        layers = synapse_layers(base_net)
    else:
        base_net, base_report = quantize_checkpoint(model)
        layers = list(base_report.layers)
    n_samples = len(open_test_split(base_net, data_dir, data_format, source=model))
    points = grid_points(grid, layers)
    tuned = _finetuned_models(finetuned, base_net)
    for _, widths in tuned:
        found = next((sweeps for w, sweeps in points if w == widths), None)
        if found is None:
            points.append((widths, ["before"]))
        elif "before" not in found:
            found.append("before")
    # every point quantizes (a bad one fails before any evaluation); from a float model, each
    # also gives the size of its weights' rounding, per layer (its noise floor's ε)
    epsilons = []
    float_model = None if artifact else load_checkpoint(model)[0]
    if float_model is not None and noise_seeds:
        noise_floor.layer_parameters(float_model, layers)
    for widths, _ in points:
        if artifact:
            _network_at(widths)
        else:
            net, qreport = quantize_checkpoint(model, widths=widths)
            epsilons.append(noise_floor.weight_epsilon(float_model, net, qreport))
    for path, widths in tuned:
        quantize_checkpoint(path, widths=widths)

    model_sha = sha256_of(model)
    partial = _Partial(out_dir, {"model_sha256": model_sha,
                                 "data": data_fingerprint(data_dir, skip=out_dir / PARTIAL_DIR),
                                 "format": data_format, "readout": readout,
                                 "eevact": __version__}, fresh)
    # the baseline, and every narrower state (what that sweep is about), are observed
    keys = [{"widths": w.to_dict(), "observe": observe != "none" and (
                observe == "all" or s[0] == "baseline" or "states" in s)} for w, s in points]
    tasks = [(None, "artifact" if artifact and s[0] == "baseline" else None) for _, s in points]
    for path, widths in tuned:
        points.append((widths, ["after"]))
        keys.append({"widths": widths.to_dict(), "observe": observe == "all",
                     "model": sha256_of(path)})
        tasks.append((str(path), f"fine-tuned {path.parent.name}: {widths.label()}"))
    rows = [partial.get(k) for k in keys]
    # the noise floors: one per row quantized from the float model, then the curve (one ε for
    # every layer); each kept like a point, under its row, sizes and seeds
    floors = [] if artifact or not noise_seeds else [
        (widths.label(), epsilons[i]) for i, (widths, _) in enumerate(points[:len(epsilons)])]
    if floors:
        floors += [(curve_label(eps), {layer: eps for layer in layers})
                   for eps in noise_floor.CURVE_EPSILONS]
    floor_keys = [{"floor": label, "epsilon": eps, "seeds": noise_seeds, "seed": seed}
                  for label, eps in floors]
    floor_values = [partial.get(k) for k in floor_keys]
    scores_path = partial.dir / ("reference_scores.pt" if artifact else "float_scores.pt")
    bar = tqdm(total=len(points) + (not artifact) + len(floors), desc="report", unit="point",
               disable=not progress)
    try:
        float_row = None
        if artifact:
            # the artifact itself (the baseline, first) is what every other row is compared with
            bar.set_postfix_str("artifact")
            if rows[0] is None or not scores_path.is_file():
                out: dict = {}
                rows[0] = _evaluate_point(keys[0]["widths"], points[0][1], keys[0]["observe"],
                                          *tasks[0], scores_out=out)
                rows[0]["agreement"] = 1.0  # the reference, compared with itself
                _save_scores(scores_path, out["scores"])
                partial.put(keys[0], rows[0])
            # prediction_agreement shifts the row by the pipeline latency, as it does for an
            # integer row against the float model; the reference already lags by as much
            latency = base_net.latency()[base_net.output_name]
            reference_scores = torch.load(scores_path, weights_only=True)[latency:]
        else:
            bar.set_postfix_str("float")
            float_row = partial.get({"float": True})
            if float_row is None or not scores_path.is_file():
                scores: dict = {}
                float_eval = evaluate_checkpoint(model, data_dir, readouts=(readout,),
                                                 batch_size=batch_size, progress=False,
                                                 data_format=data_format, scores_out=scores)[readout]
                _save_scores(scores_path, scores[readout])
                float_row = make_row(float_eval)
                partial.put({"float": True}, float_row)
            reference_scores = torch.load(scores_path, weights_only=True)
            bar.update()

        bar.update(sum(r is not None for r in rows) + sum(f is not None for f in floor_values))
        # every grid point first, then the floors
        todo = [("point", i) for i, r in enumerate(rows) if r is None] + \
            [("floor", j) for j, f in enumerate(floor_values) if f is None]
        args = (str(model), str(data_dir), data_format, readout, batch_size, reference_scores,
                str(device))

        def call(kind: str, i: int) -> tuple:
            """``(function, arguments)`` of one task (looked up now: tests replace them)."""
            if kind == "point":
                return _evaluate_point, (keys[i]["widths"], points[i][1], keys[i]["observe"],
                                         *tasks[i])
            return _floor_point, (floors[i][0], floors[i][1], noise_seeds, seed)

        def name(kind: str, i: int) -> str:
            return points[i][0].label() if kind == "point" else f"noise floor: {floors[i][0]}"

        def finished(kind: str, i: int, value: dict) -> None:
            if kind == "point":
                rows[i] = value
                partial.put(keys[i], value)
            else:
                floor_values[i] = value
                partial.put(floor_keys[i], value)
            bar.set_postfix_str(name(kind, i))
            bar.update()

        if jobs == 1 or len(todo) <= 1:
            _set_context(*args, threads=None)
            for kind, i in todo:
                bar.set_postfix_str(name(kind, i))
                function, arguments = call(kind, i)
                finished(kind, i, function(*arguments))
        else:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor, as_completed

            threads = max(1, (os.cpu_count() or 1) // jobs)
            pool = ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"),
                                       initializer=_worker_context, initargs=(*args, threads))
            try:
                futures = {}
                for kind, i in todo:
                    function, arguments = call(kind, i)
                    futures[pool.submit(function, *arguments)] = (kind, i)
                for future in as_completed(futures):
                    finished(*futures[future], future.result())
            except BaseException:  # Ctrl-C, SIGTERM, a failed point: stop now, not after the grid
                _stop_pool(pool)
                raise
            pool.shutdown(wait=True)
        tuned_floats = []
        for path, _ in tuned:
            row = partial.get({"float": sha256_of(path)})
            if row is None:
                evaluation = evaluate_checkpoint(path, data_dir, readouts=(readout,),
                                                 batch_size=batch_size, progress=False,
                                                 data_format=data_format)[readout]
                row = make_row(evaluation, label=f"fine-tuned {path.parent.name}: float",
                               sweeps=["after-float"])
                row["model"] = recorded_path(path)
                partial.put({"float": sha256_of(path)}, row)
            tuned_floats.append(row)
    finally:
        bar.close()

    floor_of = {label: value for (label, _), value in zip(floors, floor_values)}
    for i, eps in enumerate(epsilons):  # the rows quantized from the float model
        rows[i]["weight_epsilon"] = eps
        rows[i]["noise_floor"] = floor_of.get(points[i][0].label())
    reference_row = rows[0] if artifact else float_row
    reference_top1 = reference_row["top1_at_reference"]
    key = reference_key(reference_row)
    axes = {"weights": "weight_bits", "decays": "decay_bits", "thresholds": "threshold_bits",
            "states": "state_bits"}
    result = {
        "format": REPORT_FORMAT,
        "created_by": f"eevact {__version__} report",
        "mode": "artifact" if artifact else "model",
        "model": recorded_path(model),
        "model_sha256": model_sha,
        "data": recorded_path(data_dir),
        "data_format": data_format,
        "split": "test",
        "readout": readout,
        "n_samples": n_samples,
        "dt_s": base_net.dt_us * 1e-6,
        "table_times_s": [float(t) for t in TABLE_TIMES_S],
        "reference_time_s": float(key) if key is not None else None,
        "grid": grid.to_dict(),
        "layers": layers,
        "observe": observe,
        "class_names": list(base_net.class_names),
        "observation_times_s": [(t + 1) * (base_net.dt_us * 1e-6)
                                for t in range(len(reference_row["topk"]["1"]))],
        "narrowest": {sweep: narrowest(rows, reference_top1, sweep, axes[sweep])
                      for sweep in WIDTH_SWEEPS},
        "finetuned": [{"model": recorded_path(p), "widths": w.to_dict()} for p, w in tuned],
        "noise_floor": None if not floors else {
            "seeds": noise_seeds, "seed": seed,
            "curve": [{"epsilon": eps, **floor_of[curve_label(eps)]}
                      for eps in noise_floor.CURVE_EPSILONS]},
        "rows": [*([] if artifact else [float_row]), *rows, *tuned_floats],
    }
    write_outputs(result, out_dir)
    partial.remove()
    return result


def curve_label(epsilon: float) -> str:
    """The row name of the floor curve's point at ``epsilon`` (its noise's seed string)."""
    return f"epsilon {epsilon:g}"


def _save_scores(path: Path, scores) -> None:
    import torch

    from eevact.atomic import atomic_path
    with atomic_path(path) as tmp:
        torch.save(scores, tmp)
