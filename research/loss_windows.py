"""Mean training loss of runs over the same windows of iterations (each run's own ``loss_teacher``, the imitation
loss of its teacher-forced rollouts, else ``loss``), from their ``log.jsonl``: do models of different sizes learn the
same amount from an iteration?

Usage: python research/loss_windows.py NAME=LOG.jsonl[+OFFSET] ... [--windows 800-1200 1600-2000]
(``+OFFSET`` adds that many iterations to a log's, e.g. a run continued with --init:
`teacher=teacher2250/log.jsonl+750`)
"""

import argparse
import json


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("logs", nargs="+", help="NAME=LOG.jsonl or NAME=LOG.jsonl+OFFSET")
    parser.add_argument("--windows", nargs="+", default=["800-1200", "1600-2000"], help="LO-HI: iterations LO+1..HI")
    args = parser.parse_args(argv)
    windows = [tuple(int(x) for x in w.split("-")) for w in args.windows]
    print("| run | " + " | ".join(f"{lo + 1}-{hi}" for lo, hi in windows) + " |")
    print("|---|" + "---:|" * len(windows))
    for spec in args.logs:
        name, _, rest = spec.partition("=")
        path, _, offset = rest.partition("+")
        records = [json.loads(line) for line in open(path)]
        losses = [(r["iter"] + int(offset or 0), r.get("loss_teacher", r["loss"])) for r in records
                  if "iter" in r and "loss" in r]
        cells = []
        for lo, hi in windows:
            seen = [v for it, v in losses if lo < it <= hi]
            cells.append(f"{sum(seen) / len(seen):.2f}" if seen else "-")
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
