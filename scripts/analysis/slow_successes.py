#!/usr/bin/env python3
"""How much of a run's failure-detection AUC is lost to slow successes: episodes that
succeed late, typically after a regrasp or a second approach. For each method (K = 5,
full-episode score) the pooled AUC of failures against all successes, against successes
that took at most half of the suite's step budget, and at most 30 % of it.

usage: scripts/analysis/slow_successes.py RUN_DIR... [--shifts pos,env]
(each RUN_DIR holds the episodes.csv of `qualm eval run`, e.g. runs/eval6/table1)"""
import argparse, bisect, csv, statistics


def auc(failures, successes):  # failure is the positive class; ties count half
    successes = sorted(successes)
    wins = 0.0
    for f in failures:
        lo, hi = bisect.bisect_left(successes, f), bisect.bisect_right(successes, f)
        wins += lo + 0.5 * (hi - lo)
    return wins / (len(failures) * len(successes))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--shifts", default="pos,env", help="shifts to pool ('' = nominal)")
    a = ap.parse_args()
    shifts = set(a.shifts.split(","))
    for run in a.runs:
        rows = [r for r in csv.DictReader(open(run + "/episodes.csv"))
                if r["K"] == "5" and r["shift"] in shifts]
        for method in ("sampling", "perturbation"):
            rr = [r for r in rows if r["method"] == method]
            fails = [float(r["score_full"]) for r in rr if r["success"] != "1"]
            succ = [r for r in rr if r["success"] == "1"]
            if not fails or not succ:
                print(f"{run} {method}: needs both outcomes"); continue
            frac = [int(r["length"]) / int(r["max_steps"]) for r in succ]
            parts = []
            for cut in (1.0, 0.5, 0.3):
                s = [float(r["score_full"]) for r, f in zip(succ, frac) if f <= cut]
                parts.append(f"<= {cut:.1f}: n {len(s):4d} AUC {auc(fails, s):.3f}")
            print(f"{run:24s} {method:12s} failures {len(fails):4d}  successes "
                  f"(median length {statistics.median(frac):.2f} of the budget) "
                  + " | ".join(parts))


if __name__ == "__main__":
    main()
