"""Studies: train and evaluate a list of variants, write the paper's Table I and its figures.

A study file (TOML, docs/study.md) lists rows; each row names a run config file (the
layout of ``configs/paper/*.toml``: ``name``, ``preset``, ``[network]``, ``[train]``,
``[eval]``, ``[encoding]``) plus inline overrides. Settings resolve, later winning:

    preset defaults < study [train]/[network]/[encoding]/[eval] < row file < [row.*] tables

and the preset, first found wins: the command line's ``--preset``, ``[[row]] preset``, the
study's ``preset``, the row file's ``preset``, ``"tiny"``.

Rows whose resolved training spec (preset, seed, network, train, encoding, dataset) is
identical share one training run: rows that differ only in their readout (Table I rows
7/8 and 9/10) are one trained model read out two ways, evaluated by one forward pass.
Runs live under ``OUT/runs/<key>/`` with ``key`` the first 16 hex digits of the sha256 of
the canonical JSON of that spec. A run is finished when ``model.pt`` and an
``eval-<readout>.json`` for each of its readouts exist; a finished run is never redone, an
unfinished training resumes (``train_model(resume=True)``), and a changed row gets a new
key, so only changed rows are redone. After every run the study writes ``OUT/study.json``
(state), ``OUT/table.md``, ``OUT/table.json`` and the figures ``OUT/fig-*.png``, all
atomically, so an interrupted study leaves complete files for its finished rows.

Who executes the runs is the caller's choice (:func:`run_study`'s ``execute``): this
process, one after another (:func:`in_process`), or torchrun jobs, several at once
(:mod:`eevact.train.study_jobs`), each job being ``eevact study --row KEY``, which is
:func:`execute_run` of one run (:func:`select_run`) under torchrun. A job array's tasks do
one run each the same way, and ``run_study(max_runs=0)`` collects their table. Whichever
it is, this module's process alone writes the study-level files, so they do not depend on
how the runs were executed.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

from eevact.atomic import write_text
from eevact.paths import recorded_path
from eevact.errors import InputError
from eevact.early.evaluate import DEFAULT_KS, READOUTS, TABLE_TIMES_S, plot_comparison, time_key
from eevact.eventdata.events import positive_int

STUDY_KEYS = ("name", "title", "preset", "seed", "network", "train", "encoding", "eval", "row", "figure")
ROW_KEYS = ("config", "name", "preset", "seed", "network", "train", "encoding", "eval")
FIGURE_KEYS = ("name", "title", "rows", "k", "x")
TABLES = ("network", "train", "encoding", "eval")
#: [train] keys that do not change what is trained (left out of the run key).
NON_RESULT_KEYS = ("workers",)
LOSS_LABELS = {"cem": "CEM", "tet": "TET", "comb": "Comb."}
READOUT_LABELS = {"mean": "Avg. Mem.", "last": "Last Mem."}
#: Input size / channels / classes a preset's networks get when no dataset is given.
DIM_KEYS = ("in_channels", "input_size", "n_classes")
STATE_FILE = "study.json"
TABLE_MD = "table.md"
TABLE_JSON = "table.json"
RUNS_DIR = "runs"
SPEC_FILE = "spec.json"


def eval_file(readout: str) -> str:
    return f"eval-{readout}.json"


@dataclass(frozen=True)
class Row:
    """One table row: a unique ``name`` (figures, table.json), the Table's ``network`` column,
    the resolved settings and the readout."""
    name: str
    network_name: str
    config: Path
    preset: str
    seed: int
    network: dict
    train: dict
    encoding: dict
    readout: str

    @property
    def loss(self) -> str:
        return str(self.train.get("loss", "cem"))


@dataclass(frozen=True)
class FigureSpec:
    name: str
    title: str
    rows: tuple[str, ...]
    k: int = 1
    x: str = "time"


@dataclass
class Study:
    path: Path
    name: str
    title: str
    rows: list[Row]
    figures: list[FigureSpec] = field(default_factory=list)


def _read_toml(path: Path) -> dict:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"study file {path} does not exist") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"study file {path} is not valid TOML ({exc})") from None


def _check_keys(where: str, data: dict, known) -> None:
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise InputError(f"{where}: unknown key(s) {', '.join(unknown)} (known: {', '.join(known)})")


def _table(where: str, data: dict, name: str, known=None) -> dict:
    value = data.get(name, {})
    if not isinstance(value, dict):
        raise InputError(f"{where}: [{name}] must be a table")
    if known is not None:
        _check_keys(f"{where} [{name}]", value, known)
    return dict(value)


def _string(where: str, value, name: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise InputError(f"{where}: {name} must be a non-empty string, got {value!r}")
    return value


def _seed(where: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise InputError(f"{where}: seed must be a non-negative integer, got {value!r}")
    return value


def load_study(path: str | Path, *, preset: str | None = None) -> Study:
    """Reads and checks a study file; row files are read relative to it.

    ``preset`` (the command line's ``--preset``) overrides every row's preset. Errors
    (unknown keys, a missing row file, a figure naming an unknown row, duplicate row
    names) raise :class:`InputError` naming the file.
    """
    from eevact.train.training import ENCODING_KEYS, EVAL_KEYS, TRAIN_KEYS, load_train_config

    path = Path(path)
    data = _read_toml(path)
    where = f"study file {path}"
    _check_keys(where, data, STUDY_KEYS)
    name = _string(where, data.get("name", path.stem), "name")
    title = _string(where, data.get("title", name), "title")
    train_keys = tuple(TRAIN_KEYS)
    defaults = {"network": _table(where, data, "network"), "train": _table(where, data, "train", train_keys),
                "encoding": _table(where, data, "encoding", ENCODING_KEYS),
                "eval": _table(where, data, "eval", EVAL_KEYS)}
    study_preset = data.get("preset")
    if study_preset is not None:
        _string(where, study_preset, "preset")
    study_seed = _seed(where, data.get("seed", 0))
    rows_data = data.get("row", [])
    if not isinstance(rows_data, list) or not rows_data or not all(isinstance(r, dict) for r in rows_data):
        raise InputError(f"{where}: needs at least one [[row]] table")

    drafts = []
    for i, entry in enumerate(rows_data, start=1):
        at = f"{where} row {i}"
        _check_keys(at, entry, ROW_KEYS)
        if "config" not in entry:
            raise InputError(f"{at}: needs config = \"<run config file>\"")
        config = (path.parent / _string(at, entry["config"], "config")).resolve()
        if not config.is_file():
            raise InputError(f"{at}: row config file {config} does not exist")
        file_cfg = load_train_config(config)
        if file_cfg.get("streams"):
            raise InputError(f"{at}: {config} has a [streams] table, but a study trains its rows on "
                             f"the dataset's clips (train --streams trains on streams)")
        inline = {t: _table(at, entry, t, {"train": train_keys, "encoding": ENCODING_KEYS,
                                            "eval": EVAL_KEYS}.get(t)) for t in TABLES}
        merged = {t: {**defaults[t], **dict(file_cfg.get(t) or {}), **inline[t]} for t in TABLES}
        row_preset = preset or entry.get("preset") or study_preset or file_cfg.get("preset") or "tiny"
        _string(at, row_preset, "preset")
        readout = merged["eval"].get("readout", "mean")
        if readout not in READOUTS:
            raise InputError(f"{at}: unknown readout {readout!r} (choose from {', '.join(READOUTS)})")
        loss = merged["train"].get("loss", "cem")
        if loss not in LOSS_LABELS:
            raise InputError(f"{at}: unknown loss {loss!r} (choose from {', '.join(LOSS_LABELS)})")
        explicit = entry.get("name")
        network_name = _string(at, explicit, "name") if explicit is not None else (file_cfg.get("name") or config.stem)
        drafts.append({"explicit": explicit is not None, "name": network_name, "network_name": network_name,
                       "config": config, "preset": row_preset, "seed": _seed(at, entry.get("seed", study_seed)),
                       "network": merged["network"], "train": merged["train"], "encoding": merged["encoding"],
                       "readout": readout})
    # Unique labels: a name several rows share gets its loss and readout appended.
    counts: dict[str, int] = {}
    for d in drafts:
        counts[d["name"]] = counts.get(d["name"], 0) + 1
    for d in drafts:
        if counts[d["name"]] > 1 and not d["explicit"]:
            d["name"] = (f"{d['name']} ({LOSS_LABELS[d['train'].get('loss', 'cem')]}, "
                         f"{READOUT_LABELS[d['readout']]})")
    seen: set[str] = set()
    for i, d in enumerate(drafts, start=1):
        if d["name"] in seen:
            raise InputError(f"{where} row {i}: row name {d['name']!r} is used twice; give the row "
                             "a distinct name = \"...\"")
        seen.add(d["name"])
    rows = [Row(**{k: v for k, v in d.items() if k != "explicit"}) for d in drafts]

    figures = []
    figures_data = data.get("figure", [])
    if not isinstance(figures_data, list) or not all(isinstance(f, dict) for f in figures_data):
        raise InputError(f"{where}: [[figure]] entries must be tables")
    names = [r.name for r in rows]
    for i, entry in enumerate(figures_data, start=1):
        at = f"{where} figure {i}"
        _check_keys(at, entry, FIGURE_KEYS)
        fig_name = _string(at, entry.get("name"), "name")
        if not fig_name.replace("-", "").replace("_", "").isalnum():
            raise InputError(f"{at}: name {fig_name!r} may hold only letters, digits, - and _")
        fig_rows = entry.get("rows", names)
        if not isinstance(fig_rows, list) or not fig_rows:
            raise InputError(f"{at}: rows must be a non-empty list of row names")
        for r in fig_rows:
            if r not in names:
                raise InputError(f"{at}: unknown row {r!r} (rows: {'; '.join(names)})")
        k = positive_int(f"{at}: k", entry.get("k", 1))
        if k not in DEFAULT_KS:
            raise InputError(f"{at}: k must be one of {', '.join(map(str, DEFAULT_KS))}, got {k}")
        x = entry.get("x", "time")
        if x not in ("time", "synops"):
            raise InputError(f"{at}: x must be \"time\" or \"synops\", got {x!r}")
        figures.append(FigureSpec(fig_name, _string(at, entry.get("title", fig_name), "title"),
                                  tuple(fig_rows), k, x))
    if len({f.name for f in figures}) != len(figures):
        raise InputError(f"{where}: two [[figure]] tables share a name")
    return Study(path, name, title, rows, figures)


# --- resolution ---------------------------------------------------------------------------

def resolve_encoding(source, overrides: dict):
    """The dataset format's default encoding with the row's ``[encoding]`` overrides."""
    from eevact.eventdata.events import Encoding
    return Encoding.from_dict({**source.encoding.to_dict(), **overrides})


def build_config(row: Row, source=None):
    """The row's :class:`~eevact.train.network.NetworkConfig`: preset + overrides, with the
    input size, channels and classes of the dataset (``source``) or, without one, the preset's."""
    from eevact.train.network import network_config

    overrides = {k: v for k, v in row.network.items() if source is None or k not in DIM_KEYS}
    if source is not None:
        shape = resolve_encoding(source, row.encoding).frame_shape
        overrides.update(in_channels=shape[0], input_size=list(shape[1:]), n_classes=len(source.class_names))
    try:
        return network_config(row.preset, overrides)
    except InputError as exc:
        raise InputError(f"row {row.name!r} ({row.config}): {exc}") from None


def dry_run(study: Study, data_dir: str | Path | None = None, data_format: str = "folder") -> list[dict]:
    """Builds every row's network without training: ``[{"name", "params"}]`` in row order."""
    from eevact.train.network import TwoStreamNet, count_parameters

    source = None
    if data_dir is not None:
        from eevact.eventdata.formats import open_dataset
        source = open_dataset(data_dir, data_format)
    return [{"name": row.name, "params": count_parameters(TwoStreamNet(build_config(row, source)))}
            for row in study.rows]


def run_spec(row: Row, source, data_format: str) -> dict:
    """The resolved training spec that identifies a run (rows with equal specs share it)."""
    from eevact.train.losses import DEFAULT_TET_EVERY
    from eevact.train.training import TRAIN_PRESETS

    train = {k: v for k, v in {"loss": "cem", **TRAIN_PRESETS.get(row.preset, {}), **row.train}.items()
             if k not in NON_RESULT_KEYS}
    # tet_every only matters for the TET-based losses; spelled out so a default given or not is one run
    if train["loss"] == "cem":
        train.pop("tet_every", None)
    else:
        train.setdefault("tet_every", DEFAULT_TET_EVERY)
    return {"preset": row.preset, "seed": row.seed, "network": build_config(row, source).to_dict(),
            "train": train, "encoding": resolve_encoding(source, row.encoding).to_dict(),
            "data": {"format": data_format, "fingerprint": source.fingerprint()}}


def run_key(spec: dict) -> str:
    """First 16 hex digits of sha256 over the canonical JSON of a run spec."""
    text = json.dumps(spec, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# --- running ------------------------------------------------------------------------------

@dataclass
class Run:
    key: str
    spec: dict
    rows: list[Row]

    @property
    def readouts(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(r.readout for r in self.rows))


def plan_runs(study: Study, source, data_format: str) -> list[Run]:
    """Groups the rows by run key, in order of first appearance."""
    runs: dict[str, Run] = {}
    for row in study.rows:
        spec = run_spec(row, source, data_format)
        key = run_key(spec)
        runs.setdefault(key, Run(key, spec, [])).rows.append(row)
    return list(runs.values())


def _load_json(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: cannot read JSON ({exc})") from None


def run_finished(run_dir: Path, readouts) -> bool:
    from eevact.train.training import MODEL_FILE
    return (run_dir / MODEL_FILE).is_file() and all((run_dir / eval_file(r)).is_file() for r in readouts)


def finished_reports(run_dir: Path, readouts) -> dict[str, dict]:
    """The ``{readout: report}`` of a finished run, read from its ``eval-<readout>.json``."""
    return {r: _load_json(run_dir / eval_file(r)) for r in readouts}


def execute_run(run: Run, run_dir: Path, data_dir: Path, data_format: str, *, device: str = "cpu",
                threads: int = 2, eval_batch_size: int = 8, progress: bool = True,
                log: Callable[[str], None] | None = None) -> dict[str, dict] | None:
    """Trains (or resumes) one run and evaluates its missing readouts; ``{readout: report}``.

    The same call serves a run trained in this process and one trained over the processes
    of a torchrun job (:mod:`eevact.train.study_jobs`): every rank trains
    (:func:`~eevact.train.training.train_model` is the DistributedDataParallel loop under
    torchrun), rank 0 alone writes ``spec.json`` and evaluates, the other ranks return None.
    The evaluation runs with ``threads`` torch threads, as the training does, so that its
    floats do not depend on the thread count of whatever process runs it.
    """
    import torch

    from eevact.train.float_eval import evaluate_checkpoint
    from eevact.train.training import MODEL_FILE, torch_settings, torchrun_launch, train_model

    main = torchrun_launch().main
    if main:
        write_text(run_dir / SPEC_FILE, json.dumps(run.spec, indent=2, sort_keys=True) + "\n")
    model = run_dir / MODEL_FILE
    if not model.is_file():
        spec = run.spec
        row = run.rows[0]
        train = {**spec["train"], **{k: v for k, v in row.train.items() if k in NON_RESULT_KEYS}}
        train_model(data_dir, preset=spec["preset"], out_dir=run_dir, seed=spec["seed"],
                    network={k: v for k, v in row.network.items() if k not in DIM_KEYS},
                    encoding=dict(row.encoding) or None, data_format=data_format, device=device,
                    threads=threads, resume=True, log=log, progress=progress, **train)
    if not main:
        return None
    missing = [r for r in run.readouts if not (run_dir / eval_file(r)).is_file()]
    if missing:
        # the CPU's thread count; evaluation draws no random numbers, so no CUDA RNG to fork
        with torch_settings(threads, torch.device("cpu")):
            reports = evaluate_checkpoint(model, data_dir, readouts=missing, batch_size=eval_batch_size,
                                          progress=progress, data_format=data_format, device=device)
        for readout, report in reports.items():
            write_text(run_dir / eval_file(readout), json.dumps(report, indent=2) + "\n")
    return finished_reports(run_dir, run.readouts)


def study_runs(study: Study, data_dir: str | Path, data_format: str = "folder") -> list[Run]:
    """:func:`plan_runs` on the dataset at ``data_dir``: the study's runs, in the order
    ``eevact study --list`` prints them (a job array's task ``i`` is run ``i``)."""
    from eevact.eventdata.formats import open_dataset
    return plan_runs(study, open_dataset(data_dir, data_format), data_format)


def select_run(runs: list[Run], *, row: str | None = None, index: int | None = None) -> Run:
    """The run one call of a job array does: the run of the row named ``row`` (a row's
    name or a run key), or run number ``index`` (0-based, in :func:`study_runs` order)."""
    if index is not None:
        if not 0 <= index < len(runs):
            raise InputError(f"run index {index} is out of range: the study has {len(runs)} run(s), "
                             f"numbered 0 to {len(runs) - 1} (eevact study --list shows them)")
        return runs[index]
    for run in runs:
        if row == run.key or any(r.name == row for r in run.rows):
            return run
    names = "; ".join(r.name for run in runs for r in run.rows)
    raise InputError(f"no row or run key {row!r} in the study (rows: {names})")


def format_number(value, decimals: int) -> str:
    """A table cell: ``decimals`` decimals, or 3 significant digits for values that would
    show as zero that way (tiny networks); ``-`` for a missing value."""
    if value is None:
        return "-"
    if value == 0 or round(abs(value), decimals) > 0:
        return f"{value:.{decimals}f}"
    return f"{value:.3g}"


def table_rows(study: Study, runs: list[Run], reports: dict[str, dict[str, dict]]) -> list[dict]:
    """Table I rows: Top-1 (%) at the five times, Params (M), MACs/ACs (G) at 2.0 s."""
    by_row = {row.name: run for run in runs for row in run.rows}
    out = []
    for row in study.rows:
        run = by_row[row.name]
        report = reports.get(run.key, {}).get(row.readout)
        entry = {"name": row.name, "network": row.network_name, "loss": LOSS_LABELS[row.loss],
                 "readout": READOUT_LABELS[row.readout], "config": recorded_path(row.config), "run": run.key,
                 "status": "done" if report else "pending",
                 "top1": {time_key(t): None for t in TABLE_TIMES_S},
                 "params_m": None, "macs_g": None, "acs_g": None, "synops_time_s": None, "note": ""}
        if report:
            for t in TABLE_TIMES_S:
                acc = report["table"].get(time_key(t))
                entry["top1"][time_key(t)] = None if acc is None else 100 * acc["1"]
            entry["params_m"] = report["params"] / 1e6
            at = report.get("synops_at")
            if at:
                entry.update(macs_g=at["macs"] / 1e9, acs_g=at["acs"] / 1e9, synops_time_s=at["time_s"],
                             note=at.get("note", ""))
        out.append(entry)
    return out


def table_markdown(title: str, rows: list[dict]) -> str:
    """The paper's Table I layout as a markdown table."""
    times = " | ".join(f"{float(t):.1f}s" for t in TABLE_TIMES_S)
    lines = [f"# {title}", "",
             f"| Network | Loss | Readout | {times} | Params (M) | MACs (G) | ACs (G) |",
             "|" + "---|" * (3 + len(TABLE_TIMES_S) + 3)]
    notes = sorted({r["note"] for r in rows if r["note"]})
    for r in rows:
        accs = " | ".join(format_number(r["top1"][time_key(t)], 1) for t in TABLE_TIMES_S)
        lines.append(f"| {r['network']} | {r['loss']} | {r['readout']} | {accs} | "
                     f"{format_number(r['params_m'], 2)} | {format_number(r['macs_g'], 3)} | "
                     f"{format_number(r['acs_g'], 3)} |")
    lines += ["", "Top-1 accuracy in % on the test split at each observation time from the recording's "
              "start (\"-\": not reached by any recording, or the row is not finished). Effective "
              "SynOps per sample, cumulative up to 2.0 s."]
    lines += [f"Note: {n}." for n in notes]
    pending = [r["name"] for r in rows if r["status"] != "done"]
    if pending:
        lines.append(f"Pending rows: {'; '.join(pending)}.")
    return "\n".join(lines) + "\n"


def write_outputs(study: Study, out: Path, runs: list[Run], reports: dict[str, dict[str, dict]]) -> list[Path]:
    """table.md, table.json and the figures for the finished rows (atomically)."""
    rows = table_rows(study, runs, reports)
    write_text(out / TABLE_MD, table_markdown(study.title, rows))
    write_text(out / TABLE_JSON, json.dumps({"study": study.name, "title": study.title,
                                             "times_s": list(TABLE_TIMES_S), "rows": rows}, indent=2) + "\n")
    labelled = {}
    by_row = {row.name: run for run in runs for row in run.rows}
    for row in study.rows:
        report = reports.get(by_row[row.name].key, {}).get(row.readout)
        if report:
            labelled[row.name] = report
    written = []
    if not labelled:
        return written
    for fig in study.figures:
        chosen = {n: labelled[n] for n in fig.rows if n in labelled}
        if chosen:
            written.append(plot_comparison(chosen, out / f"fig-{fig.name}.png", k=fig.k, x=fig.x, title=fig.title))
    written.append(plot_comparison(labelled, out / "fig-accuracy-over-synops.png", k=1, x="synops",
                                   title=f"{study.title}: Top-1 over SynOps"))
    written.append(plot_comparison(labelled, out / "fig-top5.png", k=5, x="time",
                                   title=f"{study.title}: Top-5 over observation time"))
    return written


#: One run's outcome as an executor reports it: its ``{readout: report}``, or the one-line
#: message of its failure.
Outcome = dict[str, dict] | str


def in_process(data_dir: Path, out: Path, data_format: str, *, device: str = "cpu", threads: int = 2,
               eval_batch_size: int = 8, progress: bool = True,
               log: Callable[[str], None] | None = None) -> Callable[[list[Run]], Iterator[tuple[Run, Outcome]]]:
    """The executor of a study in one process: the runs one after another, here; a run that
    raises :class:`InputError` is reported failed with its message."""
    say = log or (lambda msg: None)

    def execute(todo: list[Run]) -> Iterator[tuple[Run, Outcome]]:
        for run in todo:
            say(f"run {run.key}: {'; '.join(r.name for r in run.rows)}")
            try:
                yield run, execute_run(run, out / RUNS_DIR / run.key, data_dir, data_format, device=device,
                                       threads=threads, eval_batch_size=eval_batch_size, progress=progress,
                                       log=log)
            except InputError as exc:
                yield run, str(exc)
    return execute


def run_study(study: Study, data_dir: str | Path, out_dir: str | Path, *, data_format: str = "folder",
              device: str = "cpu", threads: int = 2, eval_batch_size: int = 8, max_runs: int | None = None,
              progress: bool = True, log: Callable[[str], None] | None = None,
              execute: Callable[[list[Run]], Iterator[tuple[Run, Outcome]]] | None = None) -> dict:
    """Runs every unfinished run of the study (at most ``max_runs`` this call), then writes
    the table and figures. Returns the state written to ``OUT/study.json``.

    ``execute`` does the runs: given the unfinished ones, it yields ``(run, outcome)`` as
    each ends, in any order (:data:`Outcome`); by default :func:`in_process`, one after
    another; :func:`eevact.train.study_jobs.job_executor` runs them as torchrun jobs, several
    at once. Whatever the order, this process alone writes ``study.json``, the table and the
    figures (after every run, atomically), and the state lists the runs in the study's
    order, so that the files of a study do not depend on how its runs were executed. A
    failed run (an :class:`InputError`, a job's exit code) is recorded with its one-line
    message and the study goes on. ``max_runs=0`` trains nothing: it collects the table
    from the finished runs (a job array's last step).
    """
    from tqdm import tqdm

    say = log or (lambda msg: None)
    data_dir, out = Path(data_dir), Path(out_dir)
    runs = study_runs(study, data_dir, data_format)
    reports: dict[str, dict[str, dict]] = {}
    state = {"study": study.name, "config": recorded_path(study.path), "data": recorded_path(data_dir), "format": data_format,
             "runs": {run.key: {"rows": [r.name for r in run.rows], "readouts": list(run.readouts),
                                "status": "pending", "error": ""} for run in runs}}

    def save(run: Run, status: str, error: str = "") -> None:
        state["runs"][run.key].update(status=status, error=error)

    todo = []
    for run in runs:
        if run_finished(out / RUNS_DIR / run.key, run.readouts):
            reports[run.key] = finished_reports(out / RUNS_DIR / run.key, run.readouts)
            save(run, "done")
        elif max_runs is None or len(todo) < max_runs:
            todo.append(run)
    write_text(out / STATE_FILE, json.dumps(state, indent=2) + "\n")
    execute = execute or in_process(data_dir, out, data_format, device=device, threads=threads,
                                    eval_batch_size=eval_batch_size, progress=progress, log=log)
    with contextlib.closing(execute(todo)) as outcomes:
        for run, outcome in tqdm(outcomes, desc="study", unit="run", total=len(todo), disable=not progress):
            names = "; ".join(r.name for r in run.rows)
            if isinstance(outcome, str):
                say(f"run {run.key} ({names}) failed: {outcome}")
                save(run, "failed", outcome)
            else:
                say(f"run {run.key} ({names}) done")
                reports[run.key] = outcome
                save(run, "done")
            write_text(out / STATE_FILE, json.dumps(state, indent=2) + "\n")
            write_outputs(study, out, runs, reports)
    write_outputs(study, out, runs, reports)
    return state
