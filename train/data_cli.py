"""``eevact data …``: dataset commands (``data synth`` writes the synthetic benchmark)."""
from __future__ import annotations


def register(subparsers) -> None:
    data = subparsers.add_parser(
        "data", help="dataset tools (synthetic benchmark)",
        description="Dataset tools. A dataset folder holds index.csv (path,label,subject,split), "
                    "dataset.json (sensor_size, class_names, encoding) and one .npy event "
                    "recording per row.")
    sub = data.add_subparsers(dest="data_command", metavar="SUBCOMMAND")
    sub.required = True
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
    synth.add_argument("--force", action="store_true", help="replace a non-empty --out folder")
    synth.set_defaults(func=cmd_synth)


def cmd_synth(args) -> int:
    # Not via dataset.read_index: that module imports torch, which would double the run time.
    from eevact.train.synth import CLASS_NAMES, generate

    out = generate(args.out, seed=args.seed, sensor_size=tuple(args.sensor_size), n_subjects=args.subjects,
                   test_subjects=args.test_subjects, repeats=args.repeats, noise=not args.no_noise,
                   overwrite=args.force, progress=True)
    per_subject = args.repeats * len(CLASS_NAMES)
    n_train = (args.subjects - args.test_subjects) * per_subject
    n_test = args.test_subjects * per_subject
    print(f"wrote {n_train + n_test} recordings of {len(CLASS_NAMES)} classes "
          f"({n_train} train, {n_test} test) to {out}")
    return 0
