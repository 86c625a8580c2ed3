#!/usr/bin/env python3
"""Leave-one-environment-out choice among methods scored by revisit-eval.

Input: a file of lines "ENVIRONMENT PATH/metrics.json" (several pairings may share an
environment; an environment's figure is the mean R@1 of its pairings). For each environment E,
the method with the best mean over the other environments is chosen, and its R@1 on E (which
played no part in the choice) is reported. Prints every method's per-environment R@1, then the
choices, as Markdown tables."""
import collections
import json
import sys


def main(path):
    by_env = collections.OrderedDict()
    for line in open(path):
        if not line.strip():
            continue
        env, metrics = line.split()
        methods = json.load(open(metrics))["methods"]
        by_env.setdefault(env, []).append({name: m["R@1"] for name, m in methods.items()})
    envs = list(by_env)
    names = [n for n in by_env[envs[0]][0] if all(n in r for rs in by_env.values() for r in rs)]
    score = {n: {e: sum(r[n] for r in by_env[e]) / len(by_env[e]) for e in envs} for n in names}
    print("| method | " + " | ".join(envs) + " | mean | worst |")
    print("|---" * (len(envs) + 3) + "|")
    for n in names:
        v = [score[n][e] for e in envs]
        print(f"| {n} | " + " | ".join(f"{x:.3f}" for x in v) + f" | {sum(v) / len(v):.3f} | {min(v):.3f} |")
    print()
    print("| left out | chosen on the others | its R@1 left out | best possible left out |")
    print("|---|---|---|---|")
    for e in envs:
        others = [o for o in envs if o != e]
        chosen = max(names, key=lambda n: (sum(score[n][o] for o in others), n))
        best = max(score[n][e] for n in names)
        print(f"| {e} | {chosen} | {score[chosen][e]:.3f} | {best:.3f} |")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: loeo_table.py RUNS.txt")
    main(sys.argv[1])
