#!/usr/bin/env python3
"""Fits the confidence model of index/confidence.h on revisit-eval's confidence samples.

Input: one or more files of lines "ENVIRONMENT PAIRING PATH/metrics.json" (what eval/loeo.sh
writes; eval/loeo_table.py reads the same), and the method label(s) whose samples to pool
(--method, repeatable). Each run's samples are PATH/../confidence_samples.json,
{"LABEL": [[best, margin, correct, has_ground_truth], ...]} with one row per query (null
features: no answer, or one without features; never accepted). The model is

    p = 1 / (1 + exp(-(bias + w_best * best + w_margin * margin)))

fitted by Newton's method (IRLS) on the log loss plus an L2 penalty (--l2) on the two weights.
`accept` is the smallest probability from which the fitting samples' answers are right at least
--precision (0.99) of the time; written as the shortest decimal that accepts the same fitting
samples (between the last one accepted and the first one refused), so rounding the probability
in float does not move the boundary.

Prints, as Markdown: for each environment E, the model fitted on the other environments and its
figures on each of E's pairings (AUC-PR, R@100P and R@99P of the precision-recall curve by
confidence, the Brier score, and the share of queries accepted at the fold's `accept` with their
precision and recall). The conventions are revisit-eval's (eval/metrics.h), in double precision.
Then the model fitted on every environment, as the JSON block of the model sidecar's
"confidence" object: {"bias", "weights": {"best", "margin"}, "accept", "shortlist", "weight",
"fitted_on": [pairings], "samples"}, where shortlist and weight are the settings the samples were
scored with (--shortlist, --weight; inference/model_spec.h requires them). --write-sidecar FILE
--kind single|sequence stores it there (the rest of the file is kept as it is; shortlist and
weight default to the sidecar's rerank block, and to 50 for a sequence's shortlist, revisitd's
--sequence-shortlist default). Python 3 standard library only."""
import argparse
import json
import math
import os
import sys

FEATURES = ("best", "margin")


def warn(text):
    print(f"fit_confidence: {text}", file=sys.stderr)


# ---------------------------------------------------------------------------- samples

def read_json(path):
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def load_runs(paths, labels):
    """{env: {pairing: {label: [(best, margin, correct, has_gt), ...]}}} in file order."""
    runs = {}
    for path in paths:
        with open(path, encoding="utf-8") as f:
            lines = f.read().splitlines()
        for line in lines:
            if not line.strip():
                continue
            env, pairing, metrics = line.split()
            samples_path = os.path.join(os.path.dirname(metrics), "confidence_samples.json")
            if not os.path.exists(samples_path):
                warn(f"{env} {pairing}: no {samples_path}; skipped")
                continue
            samples = read_json(samples_path)
            found = {label: [tuple(row) for row in samples[label]] for label in labels if label in samples}
            if found:
                runs.setdefault(env, {}).setdefault(pairing, {}).update(found)
            else:
                warn(f"{env} {pairing}: none of {', '.join(labels)} in {samples_path}; skipped")
    return runs


def answered(rows):
    """The rows with features (queries that have an answer)."""
    return [r for r in rows if r[0] is not None and r[1] is not None]


def pooled(runs, envs):
    """Every row of the given environments, all pairings and labels together."""
    return [row for e in envs for p in runs[e].values() for rows in p.values() for row in rows]


# ---------------------------------------------------------------------------- the model

def sigmoid(z):
    if z >= 0:
        return 1 / (1 + math.exp(-z))
    e = math.exp(z)
    return e / (1 + e)


def log1p_exp(z):
    return z + math.log1p(math.exp(-z)) if z > 0 else math.log1p(math.exp(z))


def probability(model, best, margin):
    bias, w_best, w_margin = model
    return sigmoid(bias + w_best * best + w_margin * margin)


def dot(a, b):
    return sum(u * v for u, v in zip(a, b))


def penalised_loss(theta, xs, ys, penalty):
    loss = 0.0
    for x, y in zip(xs, ys):
        z = dot(theta, x)
        loss += log1p_exp(z) - y * z
    return loss + 0.5 * sum(p * t * t for p, t in zip(penalty, theta))


def solve3(a, b):
    """Solves the 3x3 system a x = b by Gaussian elimination with partial pivoting."""
    m = [row[:] + [v] for row, v in zip(a, b)]
    for c in range(3):
        pivot = max(range(c, 3), key=lambda r: abs(m[r][c]))
        m[c], m[pivot] = m[pivot], m[c]
        for r in range(c + 1, 3):
            f = m[r][c] / m[c][c]
            m[r] = [u - f * v for u, v in zip(m[r], m[c])]
    x = [0.0] * 3
    for r in (2, 1, 0):
        x[r] = (m[r][3] - sum(m[r][c] * x[c] for c in range(r + 1, 3))) / m[r][r]
    return x


def newton_step(theta, xs, ys, penalty):
    """The Newton direction H^-1 g of the penalised log loss at theta."""
    g = [p * t for p, t in zip(penalty, theta)]
    h = [[penalty[i] if i == j else 0.0 for j in range(3)] for i in range(3)]
    for x, y in zip(xs, ys):
        p = sigmoid(dot(theta, x))
        w = p * (1 - p)
        for i in range(3):
            g[i] += (p - y) * x[i]
            for j in range(3):
                h[i][j] += w * x[i] * x[j]
    return solve3(h, g)


def fit(rows, l2=1.0, iterations=100):
    """(bias, w_best, w_margin) of the rows with features; the bias takes a 1e-6 penalty only
    (so that all-right or all-wrong samples still give a finite model)."""
    data = answered(rows)
    if not data:
        raise SystemExit("fit_confidence: no samples with features to fit")
    xs = [(1.0, float(r[0]), float(r[1])) for r in data]
    ys = [float(r[2]) for r in data]
    penalty = (1e-6, l2, l2)
    theta = [0.0, 0.0, 0.0]
    loss = penalised_loss(theta, xs, ys, penalty)
    for _ in range(iterations):
        step = newton_step(theta, xs, ys, penalty)
        t = 1.0
        while t > 1e-10:  # halve the step until the loss goes down
            trial = [a - t * s for a, s in zip(theta, step)]
            trial_loss = penalised_loss(trial, xs, ys, penalty)
            if trial_loss <= loss:
                break
            t /= 2
        else:
            break
        theta, done = trial, loss - trial_loss <= 1e-12 * max(1.0, abs(loss))
        loss = trial_loss
        if done or max(abs(s) for s in step) * t < 1e-10:
            break
    return tuple(float(f"{v:.6g}") for v in theta)  # as written to the sidecar


# ---------------------------------------------------------------------------- figures

def scored(model, rows):
    """(p, correct) of every answered row, best first (descending p)."""
    return sorted(((probability(model, r[0], r[1]), r[2]) for r in answered(rows)), key=lambda s: -s[0])


def curve(scores, with_gt):
    """ConfidencePrCurve: (threshold, precision, recall) per distinct probability, descending."""
    points, tp, accepted, i = [], 0, 0, 0
    if with_gt == 0:
        return points
    while i < len(scores):
        t = scores[i][0]
        while i < len(scores) and scores[i][0] == t:
            accepted, tp, i = accepted + 1, tp + scores[i][1], i + 1
        points.append((t, tp / accepted, tp / with_gt))
    return points


def auc_pr(points):
    if not points:
        return 0.0
    area, r0, p0 = 0.0, 0.0, points[0][1]
    for _, p, r in points:
        area += (r - r0) * (p + p0) / 2
        r0, p0 = r, p
    return area


def recall_at_precision(points, precision):
    return max([r for _, p, r in points if p >= precision], default=0.0)


def shortest_between(lo, hi):
    """The shortest decimal in (lo, hi] (hi itself when none is shorter)."""
    for digits in range(1, 18):
        c = math.floor(hi * 10 ** digits) / 10 ** digits
        if lo < c <= hi:
            return c
    return hi


def accept_threshold(model, rows, precision=0.99):
    """The smallest probability at which the rows' accepted answers reach `precision` (1.0, with
    a warning, when no threshold does)."""
    scores = scored(model, rows)
    points = curve(scores, 1)  # only precision is needed: any denominator for the recall
    good = [k for k, (_, p, _) in enumerate(points) if p >= precision]
    if not good:
        warn(f"no threshold reaches precision {precision} on the fitting samples: accept = 1")
        return 1.0
    k = good[-1]
    lo = points[k + 1][0] if k + 1 < len(points) else 0.0
    return shortest_between(lo, points[k][0])


def strictest_threshold(model, runs, envs, precision=0.99):
    """`accept` for the same model on every map: the highest of the fitting environments' own
    thresholds, so that each of them alone reaches `precision` (pooled, an easy environment's
    many right answers would buy a hard one's wrong ones)."""
    return max(accept_threshold(model, pooled(runs, [e]), precision) for e in envs)


def figures(model, accept, rows):
    """The left-out figures of one pairing (and label)."""
    scores = scored(model, rows)
    with_gt = sum(1 for r in rows if r[3])
    points = curve(scores, with_gt)
    kept = [c for p, c in scores if p >= accept]
    return {
        "queries": len(rows),
        "AUC-PR": auc_pr(points) if points else None,
        "R@100P": recall_at_precision(points, 1.0) if points else None,
        "R@99P": recall_at_precision(points, 0.99) if points else None,
        "Brier": sum((p - c) ** 2 for p, c in scores) / len(scores) if scores else None,
        "accepted": len(kept) / len(rows) if rows else None,
        "precision": sum(kept) / len(kept) if kept else None,
        "recall": sum(kept) / with_gt if with_gt else None,
    }


# ---------------------------------------------------------------------------- output

def cell(v):
    return "–" if v is None else f"{v:.3f}"


def leave_one_out(runs, labels, l2, precision):
    envs = list(runs)
    if len(envs) < 2:
        warn("one environment only: no leave-one-environment-out figures")
        return
    print(f"Leave one environment out ({', '.join(labels)}; fitted on the others)\n")
    print("| left out | bias | w_best | w_margin | accept | samples |")
    print("|---|---:|---:|---:|---:|---:|")
    folds = {}
    for e in envs:
        rows = pooled(runs, [o for o in envs if o != e])
        model = fit(rows, l2)
        folds[e] = (model, strictest_threshold(model, runs, [o for o in envs if o != e], precision))
        print(f"| {e} | {model[0]:.4g} | {model[1]:.4g} | {model[2]:.4g} | {folds[e][1]:.4g} | {len(answered(rows))} |")
    cols = ["queries", "AUC-PR", "R@100P", "R@99P", "Brier", "accepted", "precision", "recall"]
    print("\n| left out | pairing | method | " + " | ".join(cols) + " |")
    print("|---|---|---" + "|---:" * len(cols) + "|")
    for e in envs:
        for pairing, by_label in runs[e].items():
            for label, rows in by_label.items():
                f = figures(*folds[e], rows)
                values = [str(f["queries"])] + [cell(f[c]) for c in cols[1:]]
                print(f"| {e} | {pairing} | {label} | " + " | ".join(values) + " |")
    print()


def sidecar_block(runs, l2, precision, settings):
    """The model fitted on every environment; `settings` ({"shortlist", "weight"} the samples
    were scored with, as inference/model_spec.h requires them) go in after `accept`."""
    envs = list(runs)
    rows = pooled(runs, envs)
    model = fit(rows, l2)
    block = {
        "bias": model[0],
        "weights": {"best": model[1], "margin": model[2]},
        "accept": strictest_threshold(model, runs, envs, precision),
    }
    block.update(settings)
    block.update({"fitted_on": [p for e in envs for p in runs[e]], "samples": len(answered(rows))})
    return block


def scored_with(a):
    """The shortlist and weight the samples were scored with: --shortlist / --weight, else (with
    --write-sidecar) the sidecar's rerank block, and for sequences revisitd's default
    --sequence-shortlist (50)."""
    rerank = read_json(a.write_sidecar).get("rerank", {}) if a.write_sidecar else {}
    default_shortlist = 50 if a.kind == "sequence" else rerank.get("shortlist")
    settings = {"shortlist": a.shortlist if a.shortlist is not None else default_shortlist,
                "weight": a.weight if a.weight is not None else rerank.get("weight")}
    missing = [k for k, v in settings.items() if v is None]
    if a.write_sidecar and missing:
        raise SystemExit(f"fit_confidence: {a.write_sidecar} has no rerank {' and '.join(missing)}: "
                         f"give --{' and --'.join(missing)}")
    return {k: v for k, v in settings.items() if v is not None}


def write_sidecar(path, kind, block):
    """Stores block as sidecar["confidence"][kind]; the other keys stay where they are, and a new
    "confidence" object goes where it sorts when the top-level keys are sorted (else last)."""
    data = read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("confidence", {}), dict):
        raise SystemExit(f"fit_confidence: {path}: not a sidecar with a \"confidence\" object")
    if "confidence" in data:
        data["confidence"][kind] = block
    else:
        keys = list(data)
        at = next((i for i, k in enumerate(keys) if k > "confidence"), len(keys)) if keys == sorted(keys) else len(keys)
        items = list(data.items())
        data = dict(items[:at] + [("confidence", {kind: block})] + items[at:])
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as out:
        out.write(json.dumps(data, indent=2, ensure_ascii=False) + "\n")
    os.replace(tmp, path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help='files of "ENV PAIRING PATH/metrics.json" lines')
    ap.add_argument("--method", action="append", required=True,
                    help="method label whose samples to fit (repeatable: pooled), e.g. reranked+seq5")
    ap.add_argument("--l2", type=float, default=1.0, help="L2 penalty on the two weights (default 1)")
    ap.add_argument("--precision", type=float, default=0.99, help="precision that sets `accept` (default 0.99)")
    ap.add_argument("--write-sidecar", metavar="FILE", help="store the model in FILE's \"confidence\" object")
    ap.add_argument("--kind", choices=["single", "sequence"], help="with --write-sidecar: the model's kind")
    ap.add_argument("--shortlist", type=int,
                    help="the (sequence) shortlist the samples were scored with (default with --write-sidecar: "
                         "the sidecar's rerank.shortlist for single, 50 for sequence)")
    ap.add_argument("--weight", type=float,
                    help="the fusion weight the samples were scored with (default: the sidecar's rerank.weight)")
    a = ap.parse_args(argv)
    if bool(a.write_sidecar) != bool(a.kind):
        ap.error("--write-sidecar and --kind go together")
    runs = load_runs(a.runs, a.method)
    if not runs:
        raise SystemExit("fit_confidence: no samples of " + ", ".join(a.method))
    leave_one_out(runs, a.method, a.l2, a.precision)
    block = sidecar_block(runs, a.l2, a.precision, scored_with(a))
    print(f"Fitted on every environment ({', '.join(runs)}):\n\n```json")
    print(json.dumps(block, indent=2))
    print("```")
    if a.write_sidecar:
        write_sidecar(a.write_sidecar, a.kind, block)
        print(f"\nwritten to {a.write_sidecar} as confidence.{a.kind}")


if __name__ == "__main__":
    main()
