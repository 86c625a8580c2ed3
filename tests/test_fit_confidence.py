#!/usr/bin/env python3
"""eval/fit_confidence.py on synthetic samples with a known logistic relation: the fit recovers
the coefficients, `accept` is the smallest threshold with precision >= 0.99 on the fitting
samples, the curve keeps revisit-eval's conventions, and the command line tabulates every
left-out pairing and merges its block into a sidecar without touching the rest of the file.
Standard library only (run by ctest as `python3 tests/test_fit_confidence.py`)."""
import difflib
import importlib.util
import json
import os
import random
import subprocess
import sys
import tempfile
import unittest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "eval", "fit_confidence.py")
_spec = importlib.util.spec_from_file_location("fit_confidence", SCRIPT)
fc = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fc)

TRUE = (-8.0, -1.5, 2.0)  # bias, w_best, w_margin: a lower best and a wider margin are surer


def read(path):
    with open(path, encoding="utf-8") as f:
        return f.read()


def write(path, text):
    with open(path, "w", encoding="utf-8") as f:
        f.write(text)


def synthetic(n, seed, model=TRUE, no_answer=0):
    """n rows [best, margin, correct, has_gt] drawn from the model, and `no_answer` rows
    without features (queries with ground truth but an empty ranking)."""
    rng = random.Random(seed)
    rows = []
    for _ in range(n):
        best, margin = rng.uniform(-9, -2), rng.uniform(0, 4)
        correct = 1 if rng.random() < fc.probability(model, best, margin) else 0
        rows.append([best, margin, correct, 1 if correct or rng.random() < 0.7 else 0])
    return rows + [[None, None, 0, 1]] * no_answer


def precision_from(model, rows, t):
    kept = [r[2] for r in rows if r[0] is not None and fc.probability(model, r[0], r[1]) >= t]
    return sum(kept) / len(kept)


def precisions_below(model, rows, t):
    """Precision of accepting p >= q, for every distinct sample probability q < t."""
    scores = sorted(((fc.probability(model, r[0], r[1]), r[2]) for r in rows), reverse=True)
    out, tp, n = [], 0, 0
    for k, (p, c) in enumerate(scores):
        tp, n = tp + c, n + 1
        if p < t and (k + 1 == len(scores) or scores[k + 1][0] != p):
            out.append(tp / n)
    return out


class Fit(unittest.TestCase):
    def test_recovers_the_coefficients_of_a_known_logistic_relation(self):
        model = fc.fit(synthetic(10000, seed=1, no_answer=50))
        for got, want, tolerance in zip(model, TRUE, (0.8, 0.15, 0.2)):
            self.assertAlmostEqual(got, want, delta=tolerance, msg=f"{model} vs {TRUE}")

    def test_accept_is_the_smallest_threshold_with_99_percent_precision_on_the_fitting_data(self):
        rows = synthetic(4000, seed=2)
        model = fc.fit(rows)
        accept = fc.accept_threshold(model, rows)
        self.assertGreater(accept, 0.5)
        self.assertLess(accept, 1.0)
        self.assertGreaterEqual(precision_from(model, rows, accept), 0.99)
        # Every lower threshold a fitting sample gives falls below 0.99.
        below = precisions_below(model, rows, accept)
        self.assertGreater(len(below), 100)
        self.assertLess(max(below), 0.99)

    def test_no_threshold_reaching_the_precision_accepts_nothing(self):
        rows = [[-5.0, 1.0, 0, 1], [-4.0, 0.5, 1, 1], [-3.0, 0.2, 0, 1]]
        self.assertEqual(fc.accept_threshold((0.0, -1.0, 0.0), rows), 1.0)

    def test_curve_keeps_revisit_evals_conventions(self):
        # The C++ test's case (tests/eval_test.cc): a false positive first, a tie entering
        # together, an unanswered query in the recall denominator. Points (P, R): (0, 0),
        # (1/2, 1/5), (2/4, 2/5); AUC 3/20.
        scores = [(0.99, 0), (0.9, 1), (0.7, 0), (0.7, 1)]
        points = fc.curve(scores, with_gt=5)
        self.assertEqual([(p, r) for _, p, r in points], [(0.0, 0.0), (0.5, 0.2), (0.5, 0.4)])
        self.assertAlmostEqual(fc.auc_pr(points), 3 / 20)
        self.assertEqual(fc.recall_at_precision(points, 1.0), 0.0)
        self.assertEqual(fc.recall_at_precision(points, 0.5), 0.4)
        self.assertEqual(fc.curve(scores, with_gt=0), [])

    def test_shortest_decimal_between_keeps_the_same_samples(self):
        # The largest decimal of the fewest digits in (lo, hi].
        self.assertEqual(fc.shortest_between(0.912, 0.95), 0.95)
        self.assertEqual(fc.shortest_between(0.0, 0.37), 0.3)
        self.assertEqual(fc.shortest_between(0.9371, 0.93756), 0.9375)
        self.assertEqual(fc.shortest_between(0.937, 0.9371), 0.9371)


class CommandLine(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        self.dir = self.tmp.name
        lines = []
        for k, (env, pairing) in enumerate([("gp", "gp_a"), ("gp", "gp_b"), ("nordland", "nl"), ("amos", "am")]):
            out = os.path.join(self.dir, pairing)
            os.makedirs(out)
            write(os.path.join(out, "metrics.json"), "{}\n")
            samples = {"m+seq5": synthetic(600, seed=10 + k, no_answer=3), "m+seq10": synthetic(300, seed=20 + k),
                       "other": [[0.0, 0.0, 1, 1]] * 5}
            write(os.path.join(out, "confidence_samples.json"), json.dumps(samples))
            lines.append(f"{env} {pairing} {out}/metrics.json")
        write(os.path.join(self.dir, "runs.txt"), "\n".join(lines) + "\n")
        self.sidecar = os.path.join(self.dir, "model.json")
        # The shipped sidecar as it is (written by nlohmann::json, 2-space indent), without any
        # "confidence" block it may have by now.
        data = json.loads(read(os.path.join(ROOT, "models", "default.json")))
        data.pop("confidence", None)
        self.original = json.dumps(data, indent=2, ensure_ascii=False) + "\n"
        write(self.sidecar, self.original)

    def tearDown(self):
        self.tmp.cleanup()

    def run_fitter(self, *args):
        done = subprocess.run([sys.executable, SCRIPT, os.path.join(self.dir, "runs.txt"), "--method", "m+seq5",
                               "--method", "m+seq10", *args], capture_output=True, text=True)
        self.assertEqual(done.returncode, 0, done.stderr)
        return done.stdout

    def test_tabulates_each_left_out_pairing_and_prints_the_block(self):
        out = self.run_fitter()
        for env, pairing in [("gp", "gp_a"), ("gp", "gp_b"), ("nordland", "nl"), ("amos", "am")]:
            for label in ("m+seq5", "m+seq10"):
                self.assertIn(f"| {env} | {pairing} | {label} | ", out)
        self.assertNotIn("| other |", out)
        block = json.loads(out.split("```json\n")[1].split("```")[0])
        self.assertEqual(list(block), ["bias", "weights", "accept", "fitted_on", "samples"])
        self.assertEqual(block["fitted_on"], ["gp_a", "gp_b", "nl", "am"])
        self.assertEqual(block["samples"], 4 * 900)
        self.assertAlmostEqual(block["weights"]["best"], TRUE[1], delta=0.3)
        self.assertAlmostEqual(block["weights"]["margin"], TRUE[2], delta=0.4)
        # The settings the samples were scored with go in after accept when given.
        out = self.run_fitter("--shortlist", "70", "--weight", "0.8")
        block = json.loads(out.split("```json\n")[1].split("```")[0])
        self.assertEqual(list(block), ["bias", "weights", "accept", "shortlist", "weight", "fitted_on", "samples"])
        self.assertEqual((block["shortlist"], block["weight"]), (70, 0.8))

    def test_sidecar_gets_both_kinds_and_keeps_the_rest_byte_for_byte(self):
        self.run_fitter("--write-sidecar", self.sidecar, "--kind", "single")
        first = read(self.sidecar)
        self.run_fitter("--write-sidecar", self.sidecar, "--kind", "sequence")
        text = read(self.sidecar)
        data = json.loads(text)
        self.assertEqual(set(data["confidence"]), {"single", "sequence"})
        self.assertEqual(data["confidence"]["single"], json.loads(first)["confidence"]["single"])
        self.assertEqual(set(data["confidence"]["sequence"]),
                         {"bias", "weights", "accept", "shortlist", "weight", "fitted_on", "samples"})
        # Defaults: the sidecar's rerank settings; a sequence's shortlist is revisitd's default, 50.
        rerank = data["rerank"]
        self.assertEqual(data["confidence"]["single"]["shortlist"], rerank["shortlist"])
        self.assertEqual(data["confidence"]["single"]["weight"], rerank["weight"])
        self.assertEqual(data["confidence"]["sequence"]["shortlist"], 50)
        self.assertEqual(data["confidence"]["sequence"]["weight"], rerank["weight"])
        # Only lines were added; every line of the original is still there, in order.
        ops = difflib.SequenceMatcher(None, self.original.splitlines(), text.splitlines(), autojunk=False).get_opcodes()
        self.assertEqual({op for op, *_ in ops}, {"equal", "insert"})
        # The top-level keys were sorted: "confidence" goes where it sorts.
        keys = list(data)
        self.assertEqual(keys, sorted(keys))


if __name__ == "__main__":
    unittest.main()
