#!/usr/bin/env python3
"""Pooled full AUC (K=5) of sampling and perturbation for several eval runs over the episodes
they share (same episode_id), so runs of different sizes compare on the same rollouts' seeds.
usage: scripts/analysis/paired_auc.py RUN_DIR... (each with episodes.csv)"""
import csv, sys, collections
def load(d):
    rows = collections.defaultdict(dict)
    for r in csv.DictReader(open(d + "/episodes.csv")):
        if r["K"] != "5": continue
        rows[r["episode_id"]][r["method"]] = (float(r["score_full"]), r["success"] == "1")
    return rows
def auc(pairs):  # failure positive
    pos = [s for s, ok in pairs if not ok]; neg = [s for s, ok in pairs if ok]
    if not pos or not neg: return float("nan")
    wins = sum((p > n) + 0.5 * (p == n) for p in pos for n in neg)
    return wins / (len(pos) * len(neg))
runs = {d: load(d) for d in sys.argv[1:]}
common = set.intersection(*(set(r) for r in runs.values()))
print("episodes shared:", len(common))
for d, r in runs.items():
    ids = sorted(common)
    succ = sum(r[i]["perturbation"][1] for i in ids)
    a_s = auc([r[i]["sampling"] for i in ids]); a_p = auc([r[i]["perturbation"] for i in ids])
    per = collections.defaultdict(list)
    for i in ids: per[i.split("/")[0]].append(i)
    ahead = sum(auc([r[i]["perturbation"] for i in v]) > auc([r[i]["sampling"] for i in v]) for v in per.values())
    print("%-28s success %4d/%d  sampling %.3f  perturbation %.3f  diff %+.3f  ahead on %d/%d suites"
          % (d, succ, len(ids), a_s, a_p, a_p - a_s, ahead, len(per)))
