"""``fpjax-report <dir>``: one report of a finished sweep, or of every job of a Hydra multirun
side by side (controllers, observer orders, references...).

    fpjax-report multirun/sweep/mismatch                # -> multirun/sweep/mismatch/report.md
    fpjax-report outputs/sweep/mc_table2 --metric rms_e1_tail --format html
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="fpjax-report", description=__doc__.split("\n\n")[0])
    ap.add_argument("dir", help="a sweep directory, or a multirun directory holding several")
    ap.add_argument("--out", default=None, help="where to write the report (default: dir)")
    ap.add_argument("--metric", default=None, help="heat-map / worst-case metric "
                    "(default: the sweep's report.metric)")
    ap.add_argument("--format", default=None, choices=("md", "html"),
                    help="md or html (default: md, fpjax.studies.sweep.REPORT_DEFAULTS)")
    ap.add_argument("--overlay", default=None, choices=("small_gain", "delay_margin", "none"))
    args = ap.parse_args(argv)
    from fpjax import report
    from fpjax.store import NotReady

    root = Path(args.dir)
    if not root.is_dir():
        print(f"fpjax: error: {root} is not a directory", file=sys.stderr)
        return 2
    problems = []
    jobs = report.find_jobs(root, problems)
    for d, why in problems:
        if jobs:  # a multirun with some jobs unfinished: report the others, say which
            print(f"fpjax-report: skipped: {why}", file=sys.stderr)
    if not jobs:
        if problems:
            for _, why in problems:
                print(f"fpjax: error: {why}", file=sys.stderr)
        else:
            print(f"fpjax: error: no finished sweep (manifest.json + results.npz) under {root}: "
                  "run fpjax-sweep first", file=sys.stderr)
        return 2
    overlay = None if args.overlay in (None,) else (False if args.overlay == "none"
                                                     else args.overlay)
    try:
        path = report.build_report(jobs, Path(args.out or root), fmt=args.format,
                                   metric=args.metric, overlay=overlay,
                                   log=lambda m: print(f"fpjax-report: {m}", file=sys.stderr))
    except KeyError as err:
        msg = str(err.args[0])
        if msg.startswith("metric="):  # the library names its argument; here, the option
            msg = (f"--metric {msg[len('metric='):]}" if args.metric is not None else
                   f"the sweep's report.metric={msg[len('metric='):]} (choose another with "
                   "--metric)")
        print(f"fpjax: error: {msg}", file=sys.stderr)
        return 2
    except NotReady as err:  # changed under us (a rerun rebuilding it, say)
        print(f"fpjax: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # an --out that cannot be written
        where = Path(args.out or root)
        print(f"fpjax: error: cannot write the report to {where} ({err.strerror or err}): "
              "give a writable directory with --out DIR", file=sys.stderr)
        return 2
    print(f"{len(jobs)} job(s) -> {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
