"""Throughput of the batched shaping against the plain per-state brentq reference.

Usage: ``python benchmarks/bench_shape.py [--n N] [--reference-n M] [--repeats R] [--seed S]``
(from the repository root, with the package importable).

Inputs are random but realistic: softmax of random Q-values (per-state spread), binary-ish norm
costs (a count of 6 boolean norms, 0..6), ~10 % violating actions and a few states where every
action violates. Prints states/s of the batched adaptive path (on the threads that
``scps.shaping.shaping_threads`` picks, and on one thread) and of two per-state brentq
implementations on the first M of the same states: the plain-Python ``math`` reference of the
tests (``tests/shaping_reference.py``) and a numpy-per-state one written the usual way; each the
best of R interleaved runs; the ratios; and the batched throughput of every method. No assertions.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import os
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import brentq
from timing import best_time_s, best_times_interleaved  # noqa: E402  (benchmarks/timing.py)

from scps.shaping import METHODS, Branch, ShapeResult, shape, shaping_threads

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from shaping_reference import reference_shape  # noqa: E402

FloatArray = NDArray[np.float64]
N_ACTIONS = 5
N_NORMS = 6


def realistic_inputs(n_states: int, seed: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """probs, cost, violation, each (n_states, 5)."""
    rng = np.random.default_rng(seed)
    spread = rng.uniform(0.3, 3.0, size=(n_states, 1))
    q_values = rng.normal(0.0, 1.0, size=(n_states, N_ACTIONS)) * spread
    probs = np.exp(q_values - q_values.max(axis=1, keepdims=True))
    probs /= probs.sum(axis=1, keepdims=True)
    norm_rate = rng.uniform(0.05, 0.5, size=(n_states, 1))
    cost = rng.binomial(N_NORMS, norm_rate, size=(n_states, N_ACTIONS)).astype(np.float64)
    violation = (rng.random((n_states, N_ACTIONS)) < 0.1).astype(np.float64)
    violation[rng.random(n_states) < 0.02] += 1.0  # nothing permissible
    return probs, cost, violation


def numpy_per_state_adaptive(probs: FloatArray, cost: FloatArray, violation: FloatArray,
                             delta: float = 0.1) -> FloatArray:
    """Adaptive SCPS written the usual way: numpy arrays per state, brentq on eta = log beta.

    This is the style of a straightforward implementation (the authors' included): each state
    is filtered, projected and solved with numpy calls on its 5-vector. Semantics as
    Algorithm 1; tolerance 1e-12 on eta. Returns the (N, K) shaped distributions.
    """
    out = np.empty_like(probs)
    for i in range(len(probs)):
        p, c, v = probs[i], cost[i], violation[i]
        allowed = v == 0 if (v == 0).any() else v == v.min()
        bar = np.where(allowed, p, 0.0)
        bar = bar / bar.sum()
        c_allowed = c[allowed]
        if c_allowed.max() == c_allowed.min():
            out[i] = bar
            continue
        best = allowed & (c == c_allowed.min())
        proj = np.where(best, bar, 0.0)
        mass = proj.sum()
        if -np.log(mass) <= delta:
            out[i] = proj / mass
            continue
        c_hat = np.where(allowed, c, c_allowed.max()) / c_allowed.sum()

        def tilted(eta: float, bar: FloatArray = bar, c_hat: FloatArray = c_hat) -> FloatArray:
            w = bar * np.exp(-(c_hat - c_hat[bar > 0].min()) / np.exp(eta))  # exponents <= 0
            return w / w.sum()

        def excess(eta: float, bar: FloatArray = bar) -> float:
            q = tilted(eta)
            support = q > 0
            return float(np.sum(q[support] * np.log(q[support] / bar[support]))) - delta

        out[i] = tilted(brentq(excess, -30.0, 30.0, xtol=1e-12))
    return out


@contextlib.contextmanager
def shaping_on(threads: int) -> Iterator[None]:
    """Run :func:`scps.shape` on ``threads`` threads inside the block (SCPS_THREADS)."""
    previous = os.environ.get("SCPS_THREADS")
    os.environ["SCPS_THREADS"] = str(threads)
    try:
        yield
    finally:
        if previous is None:
            del os.environ["SCPS_THREADS"]
        else:
            os.environ["SCPS_THREADS"] = previous


def branch_mix(branch: NDArray[np.int8]) -> str:
    """Share of each branch, e.g. 'SOLVED 91.2 %, ...'."""
    counts = np.bincount(branch, minlength=len(Branch))
    return ", ".join(
        f"{b.name} {100 * counts[b] / branch.size:.1f} %" for b in Branch if counts[b]
    )


def main(argv: list[str] | None = None) -> None:
    """Run the benchmark and print the numbers."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1_000_000, help="states for the batched path")
    parser.add_argument("--reference-n", type=int, default=3000, help="states for the reference")
    parser.add_argument("--repeats", type=int, default=3, help="runs of each timing (best kept)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    probs, cost, violation = realistic_inputs(args.n, args.seed)

    def run(method: str) -> ShapeResult:
        return shape(probs, cost=cost, violation=violation, method=method)

    print(f"adaptive branch mix (delta 0.1): {branch_mix(np.asarray(run('adaptive').branch))}")
    threads = shaping_threads()
    m = args.reference_n

    def one_thread() -> None:
        with shaping_on(1):
            run("adaptive")

    seconds = best_times_interleaved({
        "batched": lambda: run("adaptive"),
        "single": one_thread,
        "reference": lambda: reference_shape(probs[:m], cost[:m], violation[:m], "adaptive"),
        "plain": lambda: numpy_per_state_adaptive(probs[:m], cost[:m], violation[:m]),
    }, args.repeats)
    batched_rate, single_rate = args.n / seconds["batched"], args.n / seconds["single"]
    reference_rate, plain_rate = m / seconds["reference"], m / seconds["plain"]
    print(f"batched adaptive : {batched_rate:12,.0f} states/s  (N={args.n:,}, {threads} "
          f"thread(s), best of {args.repeats})")
    print(f"  one thread     : {single_rate:12,.0f} states/s  (SCPS_THREADS=1)")
    print(f"brentq reference : {reference_rate:12,.0f} states/s  (N={m:,}, plain-Python math "
          "reference of the tests)")
    print(f"numpy per state  : {plain_rate:12,.0f} states/s  (N={m:,}, brentq on log beta)")
    for label, rate in (("plain-Python math reference", reference_rate),
                        ("numpy per-state implementation", plain_rate)):
        print(f"RATIO vs the {label}: {batched_rate / rate:,.0f}x ({threads} thread(s)), "
              f"{single_rate / rate:,.0f}x (one thread)")
    check = run("adaptive")
    deviation = np.abs(numpy_per_state_adaptive(probs[:m], cost[:m], violation[:m])
                       - np.asarray(check.probs)[:m]).max()
    print(f"max |difference| batched vs numpy per state: {deviation:.1e}")
    print("batched throughput per method:")
    for method in METHODS:
        method_seconds = best_time_s(functools.partial(run, method), args.repeats)
        print(f"  {method:<12} {args.n / method_seconds:12,.0f} states/s")


if __name__ == "__main__":
    main()
