"""Run the peer comparison from the command line (journals, then a table and a figure).

Examples::

    python -m cbf_tune.comparisons.peers --out runs/peers --reduced
    python -m cbf_tune.comparisons.peers --out runs/peers --methods xopt-es --noise on
    python -m cbf_tune.comparisons.peers --out runs/peers --report

The study ``cbf-tune reproduce peers --out studies`` keeps the same journals in
studies/peers/ and runs the Xopt rows on their first 20 episodes; to give them all 100:

    python -m cbf_tune.comparisons.peers --out studies/peers --methods xopt-es xopt-safe
    cbf-tune reproduce peers --out studies     (reads every episode from the journals)
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

from . import (
    FULL,
    METHODS,
    REDUCED,
    design_gain_file,
    figure,
    load_results,
    markdown_table,
    run_episodes,
)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m cbf_tune.comparisons.peers",
        description="Safe ES against its peers on the pRad episodes.",
        epilog=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--out", type=Path, required=True, help="folder of journals and results")
    ap.add_argument("--methods", nargs="*", default=list(METHODS), choices=list(METHODS))
    ap.add_argument("--noise", choices=("off", "on", "both"), default="both")
    ap.add_argument("--reduced", action="store_true", help="a few episodes and steps")
    ap.add_argument("--report", action="store_true", help="only assemble table and figure")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    logging.getLogger("xopt").setLevel(logging.WARNING)  # it logs every step at INFO
    size = REDUCED if args.reduced else FULL
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.report:
        noises = {"off": (False,), "on": (True,), "both": (False, True)}[args.noise]
        gain_file = args.out / "prad-gains.toml"  # the "designed" row's gains, by the CLI
        if "designed" in args.methods and not gain_file.exists():
            cmd, code = design_gain_file(gain_file)
            logging.info("%s: exit %d", cmd, code)
        for nz in noises:
            for m in args.methods:
                t0 = time.perf_counter()
                journal = args.out / f"{m}_{'noisy' if nz else 'clean'}.jsonl"
                run_episodes(m, nz, size=size, journal=journal, gain_file=gain_file)
                logging.info("%s noise=%s: %.1f s", m, nz, time.perf_counter() - t0)
    res = load_results(sorted(args.out.glob("*.jsonl")), budget=size.steps)
    order = [(m, nz) for nz in (False, True) for m in METHODS if (m, nz) in res]
    rows = [res[k].row() for k in order]
    (args.out / "table.md").write_text(markdown_table(rows), encoding="utf-8")
    (args.out / "table.json").write_text(json.dumps(rows, indent=1), encoding="utf-8")
    figure({k: res[k] for k in order}, args.out / "peers.png")
    print(markdown_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
