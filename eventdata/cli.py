"""``eevact data …``: dataset commands.

``data synth`` writes the synthetic benchmark; ``data inspect`` reads a dataset in any
format (:data:`eevact.eventdata.formats.FORMATS`) one recording at a time and reports what it
holds and what is wrong with it; ``data convert`` rewrites a dataset in the folder format
(one ``.npy`` per recording), so training reads binary arrays instead of parsing CSV every
epoch. Nothing here imports torch.
"""
from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from eevact.errors import InputError
from eevact.paths import check_output_dir, check_output_file

#: How many problems ``inspect`` prints and writes; the rest are only counted.
MAX_PROBLEMS = 20
#: :data:`eevact.eventdata.formats.FORMATS`, spelled out so that building the parser imports no numpy
#: (tests/test_data_cli.py checks that they agree).
FORMAT_CHOICES = ("folder", "thu-eact-50", "thu-eact-50-chl")

FORMAT_HELP = ("dataset format: folder (index.csv + dataset.json + .npy, default), thu-eact-50 "
               "(THU E-ACT-50 CSVs + train.txt/test.txt), thu-eact-50-chl (CHL .npy + "
               "train.txt/test.txt); see docs/data-formats.md")


def add_format_argument(p) -> None:
    """``--format`` as every command that reads a dataset takes it."""
    p.add_argument("--format", default="folder", choices=FORMAT_CHOICES, help=FORMAT_HELP)


def _add_dataset_arguments(p) -> None:
    """``DIR`` (the dataset's root folder) and ``--format``, as the data commands that read a
    dataset take them."""
    p.add_argument("dir", type=Path, metavar="DIR", help="the dataset's root folder")
    add_format_argument(p)


def register(subparsers) -> None:
    data = subparsers.add_parser(
        "data", help="dataset tools (synthetic benchmark, inspect, convert, splice)",
        description="Dataset tools. A dataset folder holds index.csv (path,label,subject,split), "
                    "dataset.json (sensor_size, class_names, encoding) and one .npy event "
                    "recording per row; THU E-ACT-50 and its CHL part are read as released "
                    "(--format).")
    sub = data.add_subparsers(dest="data_command", metavar="SUBCOMMAND")
    sub.required = True
    _register_synth(sub)
    _register_inspect(sub)
    _register_convert(sub)
    _register_splice(sub)


# --- synth ---------------------------------------------------------------------------------------

def _register_synth(sub) -> None:
    synth = sub.add_parser(
        "synth", help="write the synthetic action benchmark",
        description="Write the synthetic event-camera action benchmark: 12 classes of moving "
                    "shapes rendered as ON/OFF events (a reversed pair, a sequential triplet, "
                    "periodic, small-object vs whole-frame motion, sweeps, rotations, zoom, two "
                    "objects), per-subject variation and a subject-disjoint train/test split.")
    synth.add_argument("--out", required=True, metavar="DIR", help="output dataset folder")
    synth.add_argument("--seed", type=int, default=0, metavar="S", help="random seed: the same seed writes the same bytes (default 0)")
    synth.add_argument("--sensor-size", type=int, nargs=2, default=(128, 128), metavar=("W", "H"),
                       help="sensor width and height in pixels (default 128 128; 1280 800 is THU "
                            "EACT-50's camera); frames are 32x32 either way")
    synth.add_argument("--subjects", type=int, default=12, metavar="N", help="number of subjects (default 12)")
    synth.add_argument("--test-subjects", type=int, default=3, metavar="N",
                       help="the last N subjects form the test split (default 3)")
    synth.add_argument("--repeats", type=int, default=2, metavar="N", help="recordings per subject and class (default 2)")
    synth.add_argument("--no-noise", action="store_true", help="leave out the background noise events")
    synth.add_argument("--streams", action="store_true",
                       help="write untrimmed streams instead: per subject, long recordings in which "
                            "actions of random classes occur at random times between idle "
                            "(noise only) and background (a slowly drifting object) stretches, "
                            "each with its segment list (docs/data-formats.md, 'Streams')")
    synth.add_argument("--stream-seconds", type=float, default=120.0, metavar="S",
                       help="--streams: length of each stream in seconds (default 120)")
    synth.add_argument("--streams-per-subject", type=int, default=1, metavar="N",
                       help="--streams: streams per subject (default 1)")
    synth.add_argument("--force", action="store_true", help="replace a non-empty --out folder")
    synth.set_defaults(func=cmd_synth)


def cmd_synth(args) -> int:
    # Not via dataset.read_index: that module imports torch, which would double the run time.
    from eevact.eventdata.synth import CLASS_NAMES, generate

    check_output_dir(args.out, "--out")
    if args.streams:
        from eevact.eventdata.streams import generate_streams
        out = generate_streams(args.out, seed=args.seed, sensor_size=tuple(args.sensor_size),
                               n_subjects=args.subjects, test_subjects=args.test_subjects,
                               streams_per_subject=args.streams_per_subject,
                               duration_s=args.stream_seconds, overwrite=args.force, progress=True)
        n = args.subjects * args.streams_per_subject
        n_test = args.test_subjects * args.streams_per_subject
        print(f"wrote {n} streams of {args.stream_seconds:g} s ({n - n_test} train, {n_test} test) "
              f"to {out}")
        return 0
    out = generate(args.out, seed=args.seed, sensor_size=tuple(args.sensor_size), n_subjects=args.subjects,
                   test_subjects=args.test_subjects, repeats=args.repeats, noise=not args.no_noise,
                   overwrite=args.force, progress=True)
    per_subject = args.repeats * len(CLASS_NAMES)
    n_train = (args.subjects - args.test_subjects) * per_subject
    n_test = args.test_subjects * per_subject
    print(f"wrote {n_train + n_test} recordings of {len(CLASS_NAMES)} classes "
          f"({n_train} train, {n_test} test) to {out}")
    return 0


# --- inspect -------------------------------------------------------------------------------------

def _register_inspect(sub) -> None:
    p = sub.add_parser(
        "inspect", help="check a dataset and summarise it (run it right after a download)",
        description="Reads every listed recording once, one at a time (never all events at "
                    "once), and reports recordings per split and class, subjects, events and "
                    "duration per recording (min/median/max), and the problems found: missing, "
                    "empty or malformed files and list lines, labels out of range, duplicate "
                    "entries, recordings or subjects in both splits, classes absent from a split. "
                    f"It keeps going past problems and prints the first {MAX_PROBLEMS}. "
                    "Exit code: 0 when no problem was found, 1 when problems were found, 2 on "
                    "bad usage (unknown format, DIR not a folder).")
    _add_dataset_arguments(p)
    p.add_argument("--json", type=Path, metavar="OUT", help="also write the report as JSON")
    p.add_argument("--limit", type=int, metavar="N",
                   help="read only the first N recordings of each split (a quick look; lists are "
                        "still checked in full)")
    p.add_argument("--workers", type=int, default=1, metavar="N",
                   help="recordings read in parallel threads (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(func=cmd_inspect)


def _summary(values) -> dict | None:
    import numpy as np
    if not values:
        return None
    a = np.asarray(values, dtype=np.float64)
    return {"min": float(a.min()), "median": float(np.median(a)), "max": float(a.max())}


def _read_one(source, record):
    """``(events, duration_s, stats)`` of one recording, or the error's message; no events kept."""
    try:
        events, stats = source.load_events_with_stats(record)
    except InputError as exc:
        return str(exc)
    except (OSError, MemoryError, ValueError) as exc:
        return f"{record.path}: cannot read: {exc}"
    if events.size == 0:
        return f"{record.path}: no event lies on the {source.sensor_size[0]}x{source.sensor_size[1]} sensor"
    duration = (int(events["t"][-1]) - int(events["t"][0])) / 1e6
    return int(events.size), duration, stats


def inspect_dataset(root, format: str = "folder", *, limit: int | None = None, workers: int = 1,
                    progress: bool = True, max_problems: int = MAX_PROBLEMS) -> dict:
    """The ``data inspect`` report (see its ``--help``) as a dict.

    Keys: ``root``, ``format``, ``sensor_size``, ``class_names``, ``fingerprint``,
    ``splits`` → ``{"train"|"test": {"recordings", "read", "per_class" {name: n},
    "subjects" [...], "events" {min, median, max} | None, "events_total",
    "duration_s" {min, median, max} | None, "dropped_polarity_0", "dropped_out_of_range"}}``
    (``events`` counts events on the sensor; ``duration_s = (t_last − t_first) / 10⁶``),
    ``problems`` (the first ``max_problems``, one line each), ``problems_total``.
    Reads one recording per worker at a time; only per-recording counts are kept.
    """
    from tqdm import tqdm

    from eevact.eventdata.events import positive_int
    from eevact.eventdata.formats import SPLITS, scan_dataset

    workers = positive_int("--workers", workers)
    if limit is not None:
        limit = positive_int("--limit", limit)
    source, problems = scan_dataset(root, format)
    report = {"root": str(Path(root)), "format": format, "sensor_size": None, "class_names": None,
              "fingerprint": None, "splits": {}}
    if source is not None:
        report.update(sensor_size=list(source.sensor_size), class_names=list(source.class_names),
                      fingerprint=source.fingerprint())
        problems += _entry_problems(source)
        names = source.class_names
        chosen = []
        for split in SPLITS:
            rows = [r for r in source.records if r.split == split]
            per_class = {name: 0 for name in names}
            for r in rows:
                per_class[names[r.label]] += 1
            report["splits"][split] = {
                "recordings": len(rows), "read": 0, "per_class": per_class,
                "subjects": sorted({r.subject for r in rows}), "events": None, "events_total": 0,
                "duration_s": None, "dropped_polarity_0": 0, "dropped_out_of_range": 0}
            absent = [f"{i} ({n})" for i, n in enumerate(names) if per_class[n] == 0]
            if rows and absent:
                more = f" and {len(absent) - 8} more" if len(absent) > 8 else ""
                problems.append(f"the {split} split has no recording of {len(absent)} class(es): "
                                + ", ".join(absent[:8]) + more)
            chosen += rows[:limit] if limit else rows
        counts = {s: ([], []) for s in SPLITS}
        bar = tqdm(total=len(chosen), desc="inspect", unit="rec", disable=not progress)
        pool = ThreadPoolExecutor(max_workers=workers)
        try:
            for record, result in zip(chosen, pool.map(lambda r: _read_one(source, r), chosen)):
                bar.update()
                if isinstance(result, str):
                    problems.append(result)
                    continue
                n, duration, stats = result
                split = report["splits"][record.split]
                split["read"] += 1
                split["events_total"] += n
                split["dropped_polarity_0"] += stats["dropped_polarity_0"]
                split["dropped_out_of_range"] += stats["dropped_out_of_range"]
                counts[record.split][0].append(n)
                counts[record.split][1].append(duration)
        finally:
            pool.shutdown(cancel_futures=True)  # on Ctrl-C, do not read the rest first
        bar.close()
        for split in SPLITS:
            report["splits"][split]["events"] = _summary(counts[split][0])
            if report["splits"][split]["events"] is not None:
                report["splits"][split]["events"] = {k: int(v) if float(v).is_integer() else v
                                                     for k, v in report["splits"][split]["events"].items()}
            report["splits"][split]["duration_s"] = _summary(counts[split][1])
    report["problems"] = problems[:max_problems]
    report["problems_total"] = len(problems)
    return report


def _entry_problems(source) -> list[str]:
    """Duplicate entries, recordings listed in both splits, subjects in both splits."""
    problems, first = [], {}
    for record, where in zip(source.records, source.where or [""] * len(source.records)):
        seen = first.get(record.path)
        if seen is None:
            first[record.path] = (record, where)
        elif seen[0].split == record.split:
            problems.append(f"{where}: duplicate entry, {record.path} is already listed at {seen[1]}")
        else:
            problems.append(f"{where}: {record.path} is in both splits (also {seen[1]})")
    subjects = [{r.subject for r in source.records if r.split == s and r.subject != "unknown"}
                for s in ("train", "test")]
    shared = sorted(subjects[0] & subjects[1])
    if shared:
        problems.append(f"subject(s) in both splits (the split should be by subject): {', '.join(shared)}")
    return problems


def format_report(report: dict) -> str:
    """The human-readable summary of an :func:`inspect_dataset` report."""
    lines = [f"{report['root']} ({report['format']})"]
    if report["sensor_size"]:
        w, h = report["sensor_size"]
        lines[0] += f": sensor {w}x{h}, {len(report['class_names'])} classes"
    for split, s in report["splits"].items():
        present = sum(1 for v in s["per_class"].values() if v)
        text = (f"{split}: {s['recordings']} recordings, {len(s['subjects'])} subject(s), "
                f"{present} of {len(s['per_class'])} classes present, {s['read']} read")
        if s["events"]:
            e, d = s["events"], s["duration_s"]
            text += (f"; events per recording min {e['min']:,} / median {e['median']:,} / max "
                     f"{e['max']:,}; duration min {d['min']:.2f} / median {d['median']:.2f} / max "
                     f"{d['max']:.2f} s")
        if s["dropped_polarity_0"] or s["dropped_out_of_range"]:
            text += (f"; dropped {s['dropped_polarity_0']:,} polarity-0 rows, "
                     f"{s['dropped_out_of_range']:,} off-sensor events")
        lines.append(text)
    total = report["problems_total"]
    if total:
        lines.append(f"{total} problem(s):")
        lines += [f"  {p}" for p in report["problems"]]
        if total > len(report["problems"]):
            lines.append(f"  ... and {total - len(report['problems'])} more")
    else:
        lines.append("no problems found")
    return "\n".join(lines)


def cmd_inspect(args) -> int:
    from eevact.atomic import write_text

    if args.json is not None:
        check_output_file(args.json, "--json", inputs=[("DIR", args.dir)])
    if not args.dir.is_dir():
        raise InputError(f"dataset folder {args.dir} does not exist")
    report = inspect_dataset(args.dir, args.format, limit=args.limit, workers=args.workers,
                             progress=not args.no_progress)
    if args.json is not None:
        write_text(args.json, json.dumps(report, indent=2) + "\n")
    print(format_report(report))
    return 1 if report["problems_total"] else 0


# --- convert -------------------------------------------------------------------------------------

def _register_convert(sub) -> None:
    p = sub.add_parser(
        "convert", help="rewrite a dataset in the folder format (.npy per recording)",
        description="Reads every listed recording (any --format) and writes OUT as a dataset "
                    "folder: OUT/recordings/<split>/<name>.npy (sorted events, off-sensor events "
                    "dropped), index.csv (path,label,subject,split) and dataset.json (sensor size, "
                    "class names, the format's default encoding, the source's fingerprint). "
                    "index.csv and dataset.json are written last, so OUT is a dataset only once "
                    "complete; a rerun keeps the .npy files already written (resume) unless "
                    "--force. Exit code: 0 when every recording was converted, 1 when "
                    "--skip-bad left some out, 2 on bad usage or (without --skip-bad) the first "
                    "bad recording.")
    _add_dataset_arguments(p)
    p.add_argument("--out", type=Path, required=True, metavar="FOLDER", help="output dataset folder")
    p.add_argument("--skip-bad", action="store_true",
                   help="leave out recordings (and list lines) that cannot be read, and say which")
    p.add_argument("--force", action="store_true", help="rewrite .npy files that are already in OUT")
    p.add_argument("--workers", type=int, default=1, metavar="N",
                   help="recordings converted in parallel threads (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(func=cmd_convert)


def _output_names(records) -> list[str]:
    """``recordings/<split>/<stem>.npy`` per record; a repeated stem gets ``_2``, ``_3``…"""
    names, used = [], {}
    for r in records:
        base = f"recordings/{r.split}/{Path(r.path).stem}"
        used[base] = used.get(base, 0) + 1
        names.append(f"{base}.npy" if used[base] == 1 else f"{base}_{used[base]}.npy")
    return names


def convert_dataset(root, format: str, out, *, skip_bad: bool = False, force: bool = False,
                    workers: int = 1, progress: bool = True) -> dict:
    """Writes ``out`` in the folder format (see ``data convert --help``). Returns
    ``{"out", "converted", "kept", "skipped" [problem lines]}``. A recording listed twice in
    the same split is written once."""
    import numpy as np
    from tqdm import tqdm

    from eevact.atomic import atomic_path, write_text
    from eevact.eventdata.events import positive_int
    from eevact.eventdata.formats import INDEX_FILE, META_FILE, scan_dataset
    from eevact.eventdata.synth import _index_csv

    workers = positive_int("--workers", workers)
    out = Path(out)
    source, problems = scan_dataset(root, format)
    if source is None or (problems and not skip_bad):
        raise InputError(problems[0])
    if out.resolve() == source.root.resolve():
        raise InputError(f"--out {out} is the dataset folder itself; choose another folder")
    seen, records = set(), []
    for r in source.records:
        if (r.path, r.split) not in seen:
            seen.add((r.path, r.split))
            records.append(r)
    names = _output_names(records)
    skipped, kept = list(problems), 0

    def convert(item):
        record, name = item
        target = out / name
        if target.is_file() and not force:
            return "kept"
        try:
            events = source.load_events(record)
        except InputError as exc:
            return str(exc)
        if events.size == 0:
            return f"{record.path}: no event lies on the sensor"
        target.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(target) as tmp, open(tmp, "wb") as f:
            np.save(f, events, allow_pickle=False)
        return "written"

    rows = []
    bar = tqdm(total=len(records), desc="convert", unit="rec", disable=not progress)
    pool = ThreadPoolExecutor(max_workers=workers)
    try:
        for record, name, result in zip(records, names, pool.map(convert, zip(records, names))):
            bar.update()
            if result in ("kept", "written"):
                kept += result == "kept"
                rows.append((name, record.label, record.subject, record.split))
            elif skip_bad:
                skipped.append(result)
            else:
                raise InputError(result)
    finally:
        pool.shutdown(cancel_futures=True)  # on an error or Ctrl-C, convert nothing more
    bar.close()
    if not rows:
        raise InputError(f"no recording of {source.root} could be converted")
    meta = {"format": "eevact-dataset/1", "sensor_size": list(source.sensor_size),
            "class_names": list(source.class_names), "encoding": source.encoding.to_dict(),
            "flip_labels": list(source.flip_labels),
            "source": {"format": source.format, "root": str(source.root.resolve()),
                       "fingerprint": source.fingerprint(), "skipped": len(skipped)}}
    write_text(out / INDEX_FILE, _index_csv(rows))
    write_text(out / META_FILE, json.dumps(meta, indent=2) + "\n")
    return {"out": str(out), "converted": len(rows), "kept": kept, "skipped": skipped}


def cmd_convert(args) -> int:
    check_output_dir(args.out, "--out", inputs=[("DIR", args.dir)])
    result = convert_dataset(args.dir, args.format, args.out, skip_bad=args.skip_bad, force=args.force,
                             workers=args.workers, progress=not args.no_progress)
    print(f"converted {result['converted']} recordings ({result['kept']} already there) to "
          f"{result['out']}" + (f"; left out {len(result['skipped'])}:" if result["skipped"] else ""))
    for line in result["skipped"][:MAX_PROBLEMS]:
        print(f"  {line}")
    if len(result["skipped"]) > MAX_PROBLEMS:
        print(f"  ... and {len(result['skipped']) - MAX_PROBLEMS} more")
    return 1 if result["skipped"] else 0


# --- splice --------------------------------------------------------------------------------------

def _register_splice(sub) -> None:
    p = sub.add_parser(
        "splice", help="build untrimmed training streams from a dataset's trimmed clips",
        description="Concatenates each subject's clips (any --format), split by split, in a seeded "
                    "random order into streams of about --stream-seconds, with an idle gap of "
                    "--gap-s seconds before each clip filled with noise events at the subject's "
                    "noise level as estimated from its clips. Writes a stream folder as "
                    "'data synth --streams' does (streams.json, streams/*.npy, *.segments.csv; "
                    "docs/data-formats.md, 'Streams'), which evaluate-streams and "
                    "calibrate-trigger --idle read. Reads every clip twice, one at a time. "
                    "Exit code: 0 on success, 2 on bad input.")
    _add_dataset_arguments(p)
    p.add_argument("--out", type=Path, required=True, metavar="STREAMS", help="output stream folder")
    p.add_argument("--seed", type=int, default=0, metavar="S",
                   help="random seed: the same seed and dataset write the same bytes (default 0)")
    p.add_argument("--stream-seconds", type=float, default=120.0, metavar="S",
                   help="about how long each stream is, seconds (default 120)")
    p.add_argument("--gap-s", type=float, nargs=2, default=(2.0, 8.0), metavar=("LO", "HI"),
                   help="idle gap before each clip, uniform in [LO, HI] seconds (default 2 8)")
    p.add_argument("--force", action="store_true", help="replace a non-empty --out folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(func=cmd_splice)


def cmd_splice(args) -> int:
    from eevact.eventdata.splice import splice
    from eevact.eventdata.streams import read_streams

    check_output_dir(args.out, "--out", inputs=[("DIR", args.dir)])
    if not args.dir.is_dir():
        raise InputError(f"dataset folder {args.dir} does not exist")
    out = splice(args.dir, args.format, args.out, seed=args.seed, stream_seconds=args.stream_seconds,
                 gap_s=tuple(args.gap_s), overwrite=args.force, progress=not args.no_progress)
    _, entries = read_streams(out)
    n_test = sum(e["split"] == "test" for e in entries)
    print(f"wrote {len(entries)} streams ({len(entries) - n_test} train, {n_test} test) of "
          f"{sum(e['actions'] for e in entries)} clips, "
          f"{sum(e['duration_us'] for e in entries) / 1e6:.1f} s in all, to {out}")
    return 0
