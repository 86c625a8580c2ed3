#!/usr/bin/env python3
"""Tables of leave-one-environment-out (and other) runs scored by revisit-eval.

Input: a file of lines "ENVIRONMENT PAIRING PATH/metrics.json" (eval/loeo.sh and
eval/rerank_select.sh write them). Methods of the same pairing from several files are merged;
an environment's figure is the mean over its pairings. Prints, as Markdown, each method's figure
per environment with the mean and the worst, for R@1 (and --metric others); with --choose, for
each environment E the method with the best mean over the other environments, and its figure on
E, which played no part in choosing it."""
import argparse
import collections
import json
import re


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("runs")
    ap.add_argument("--metric", action="append", help="metric(s) to tabulate (default R@1)")
    ap.add_argument("--choose", action="store_true", help="also choose a method per left-out environment")
    ap.add_argument("--among", default="", help="with --choose: only methods whose name matches this regex")
    a = ap.parse_args()
    pairs = collections.OrderedDict()  # env -> pairing -> method -> metrics
    for line in open(a.runs):
        if not line.strip():
            continue
        env, pairing, path = line.split()
        methods = json.load(open(path))["methods"]
        pairs.setdefault(env, collections.OrderedDict()).setdefault(pairing, {}).update(methods)
    envs = list(pairs)
    names = []
    for e in envs:
        for p in pairs[e].values():
            names += [n for n in p if n not in names]
    # A method scored on only some environments (e.g. sequences, which a webcam is not) is shown
    # there, with its mean and worst over those; only methods scored everywhere can be chosen.
    everywhere = [n for n in names if all(n in p for e in envs for p in pairs[e].values())]
    for metric in a.metric or ["R@1"]:
        score = {n: {e: sum(p[n][metric] for p in pairs[e].values()) / len(pairs[e])
                     for e in envs if all(n in p for p in pairs[e].values())} for n in names}
        print(f"{metric}\n")
        print("| method | " + " | ".join(envs) + " | mean | worst |")
        print("|---" * (len(envs) + 3) + "|")
        for n in names:
            v = [score[n][e] for e in envs if e in score[n]]
            if not v:
                continue
            cells = [f"{score[n][e]:.3f}" if e in score[n] else "–" for e in envs]
            print(f"| {n} | " + " | ".join(cells) + f" | {sum(v) / len(v):.3f} | {min(v):.3f} |")
        print()
        names_all = [n for n in everywhere if re.search(a.among, n)]
        if a.choose and not names_all:
            print(f"(no method scored everywhere matches --among {a.among!r})\n")
        elif a.choose:
            print("| left out | chosen on the others | its " + metric + " left out | best possible left out |")
            print("|---|---|---|---|")
            for e in envs:
                others = [o for o in envs if o != e]
                chosen = max(names_all, key=lambda n: (sum(score[n][o] for o in others), n))
                best = max(score[n][e] for n in names_all)
                print(f"| {e} | {chosen} | {score[chosen][e]:.3f} | {best:.3f} |")
            print()


if __name__ == "__main__":
    main()
