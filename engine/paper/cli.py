"""``hordewatch reproduce``: the command line of the paper's reproduction (:mod:`engine.paper.experiments`).

``python -m engine.paper`` is the same command. The flags choose the size (``--tiny``,
``--quick``, ``--full``), the data (``--data FILE.csv``, default the simulated session, read
with the CSV dialect flags of :func:`engine.datasets.add_dialect_arguments`: ``--separator``,
``--decimal``, ``--time-column``, ``--time-format``, ``--ignore``, ``--step``), the
output folder (``--out DIR``, whose ``runs/`` is the resume cache), the processes
(``--workers``), the error that picks the best settings (``--select``) and the coder's
normalisation of the faulty streams (``--normalisation``, :mod:`engine.paper.streams`); the report
(:mod:`engine.paper.report`) goes into ``--out`` and the findings table to stdout.

Examples
--------
>>> parse_args(["--tiny", "--out", "x"]).size, parse_args(["--out", "x"]).size
('tiny', 'quick')
>>> parse_args(["--out", "x"]).normalisation, parse_args(["--out", "x", "--normalisation", "per-stream"]).normalisation
('healthy-range', 'per-stream')
>>> dialect_from_args(parse_args(["--out", "x", "--separator", ";", "--decimal", ","])).flags()
"--separator ';' --decimal ','"
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from dataclasses import replace
from pathlib import Path

from engine.datasets import CsvDialect, CsvFormatError, add_dialect_arguments, dialect_from_args, read_csv, write_csv

from engine.paper import experiments
from engine.paper.experiments import CONFIGS, run_all, source
from engine.paper.findings import findings_markdown
from engine.paper.report import write_report
from engine.paper.streams import NORMALISATIONS, fault_group, load_stream

__all__ = ["main", "parse_args"]


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="hordewatch reproduce", description=experiments.__doc__.split("\n")[0])
    size = parser.add_mutually_exclusive_group()
    for name in ("tiny", "quick", "full"):
        size.add_argument(f"--{name}", dest="size", action="store_const", const=name,
                          help=_SIZE_HELP[name])
    parser.add_argument("--data", metavar="FILE.csv",
                        help="a recorded session: one column per sensor and a time column (see the dialect flags); "
                             "its gaps start new episodes, its missing values are held (see the report)")
    parser.add_argument("--fault-sensors", metavar="NAMES", default=None,
                        help="with --data: the sensors (comma-separated names) the paper's faults go into, as into "
                             "the MPL's elbow; default: the MPL's elbow by name, a Universal Robots arm's joint J2 "
                             "(its elbow: Current_J2, Speed_J2, Temperature_J2), else the first four columns (said so)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder (runs/ inside it is the resume cache)")
    parser.add_argument("--workers", type=int, default=None, help="processes (default 2; 1 for --tiny)")
    parser.add_argument("--select", choices=("normalised", "paper"), default="normalised",
                        help="error that picks the best settings and TD's per-GVF step sizes (default normalised: "
                             "the paper's RMSE favours predicting 0, see the report)")
    parser.add_argument("--normalisation", choices=NORMALISATIONS, default=NORMALISATIONS[0],
                        help="how the coder normalises the faulty streams (default healthy-range: fixed ranges, the "
                             "healthy session's minima and maxima, readings outside clipped and counted, as a deployed "
                             "system does; per-stream: each stream over its own values, faulty ones included, under "
                             "which the paper's stuck and broken elbows are the same coder input); the faulty "
                             "experiments are also run under the other one, for the report")
    add_dialect_arguments(parser)
    parser.set_defaults(size="quick")
    return parser.parse_args(argv)


def prepared_data(path: str, dialect: CsvDialect, out_dir: Path, log=print) -> str:
    """The CSV the runs read: ``path`` itself in the default dialect, else a copy in it.

    The runs rebuild their stream from a path (:mod:`engine.paper.streams`), in the default
    dialect; a file in another one is read once here and written in the default dialect to
    ``out_dir/data/<name>-<digest>.csv`` (missing values kept as ``nan``; the digest of the
    content keeps the resume cache apart for another dialect). Says what was read.
    """
    stream = read_csv(path, dialect)
    gaps = stream.gaps() if stream.n_steps > 1 else []
    log(f"{path}: {stream.n_steps} readings of {stream.n_sensors} sensors, sample period "
        f"{stream.sample_period_s:.4g} s, {len(gaps)} gap(s) over 10 sample periods ("
        + ", ".join(f"{gap.seconds:,.0f} s before reading {gap.index}" for gap in gaps)
        + ("; " if gaps else "") + "each starts a new episode in every run, returns are cut there, nothing is "
        f"filled in), {int(stream.missing_counts().sum())} missing value(s) (held at the sensor's last "
        "value within a stretch, readings with none skipped: engine.datasets.MissingValueHold)")
    if dialect == CsvDialect():
        return path
    if "t" in stream.sensor_names:
        raise CsvFormatError(f"a sensor of {path!r} is named 't', the converted copy's time column: rename it")
    folder = out_dir / "data"
    folder.mkdir(parents=True, exist_ok=True)
    scratch = folder / f".{Path(path).stem}.partial.csv"
    write_csv(scratch, stream)
    digest = hashlib.sha256(scratch.read_bytes()).hexdigest()[:12]
    target = folder / f"{Path(path).stem}-{digest}.csv"
    scratch.replace(target)
    log(f"{path}: read with {dialect.flags()}; the runs read its copy {target}")
    return str(target)


_SIZE_HELP = {
    "tiny": "a smoke test, its verdicts not counted: seconds, 2 tiny coders, coarse 2.65 s steps, 2 trials (the test "
            "suite's)",
    "quick": "default: n in {2500,5000,10000,20000} x eta in {0.008,0.032}, 11 TD step sizes, 5 trials (3 with "
             "faults, and 3 of each variant: the other normalisation, the stuck elbow relative to the range), 6 initial "
             "step sizes in experiment 4; 6.5 min on 2 idle cores before the variants were added, 55 min measured on a "
             "shared, loaded machine",
    "full": "the paper's grid (n 4 x eta 6 x 11 step sizes), 30 trials (10 of each variant); over an hour on 2 idle "
            "cores",
}


def main(argv=None) -> int:
    """``hordewatch reproduce``: run the experiments and write the report into ``--out``."""
    args = parse_args(argv)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    config = CONFIGS[args.size]
    if args.fault_sensors:
        if not args.data:
            raise SystemExit("hordewatch reproduce: --fault-sensors is for a recording (--data); the simulated "
                             "session's faults go into its elbow, as the paper's")
        config = replace(config, fault_sensors=tuple(n.strip() for n in args.fault_sensors.split(",") if n.strip()))
    if args.data:
        try:
            args.data = prepared_data(args.data, dialect_from_args(args), out_dir,
                                      log=lambda line: print(line, file=sys.stderr, flush=True))
            stream = load_stream(source(config, args.data, 0))
            group = fault_group(stream.sensor_names, config.fault_sensors)
        except (OSError, ValueError) as error:
            raise SystemExit(f"hordewatch reproduce: {error}")
        print(f"faults go into the {group['label']}: {', '.join(group['names'])} ({group['how']})",
              file=sys.stderr, flush=True)
    results = run_all(config, out_dir, args.data, args.workers, criterion=args.select, normalisation=args.normalisation)
    stream = load_stream(source(config, args.data, 0))
    findings = write_report(results, stream, out_dir)
    print(f"report written to {out_dir} in {results['wall_seconds']:.0f} s", file=sys.stderr)
    if config.name == "tiny":
        print("SMOKE TEST (--tiny): the verdicts below exercise the code and are not counted.")
    print(findings_markdown(findings))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
