"""The compiled kde sums in ``kde_entropy`` against a dense float64 numpy form, and the timing of the batch.

Run: .venv/bin/python bench/entropy_precision.py
Prints, for realistic particle sets (M*C = 50 sets of K = 320 particles in 3D, and the Fig. 2 test
distributions), the largest |H_kernel - H_dense| (nats; the dense form is eq. 9 with numpy's exp and a
log-sum-exp inner sum, built independently of the kernel) and the time per batched call.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.special import logsumexp
from touchreg.core.entropy import gauss_entropy, kde_entropy, rbpf_entropy
from touchreg.core.entropy_testdist import sample_method_one, sample_method_two


def dense_kde_entropy(s: np.ndarray, w: np.ndarray, n: float, sigma: float, rows: int = 256) -> np.ndarray:
    """Eq. 9, float64, ``-sum_j w_j logsumexp_i(log w_i - 1/2 (|s_j - s_i| / sigma)^n)``, constant omitted."""
    s = s.reshape(-1, *s.shape[-2:])
    w = w.reshape(-1, s.shape[1])
    w = w / w.sum(axis=1, keepdims=True)
    H = np.zeros(len(s))
    with np.errstate(divide="ignore"):
        lw = np.log(w)
    for b in range(len(s)):
        for r0 in range(0, s.shape[1], rows):
            r = np.linalg.norm(s[b, r0:r0 + rows, None] - s[b, None], axis=-1)
            log_f = logsumexp(lw[b][None] - 0.5 * (r / sigma) ** n, axis=1)
            wj = w[b, r0:r0 + rows]
            H[b] -= np.sum(np.where(wj > 0, wj * log_f, 0.0))
    return H


def motion_selection_batches(rng: np.random.Generator, B: int = 50, K: int = 320) -> dict[str, tuple]:
    """Hypothetical particle sets as Algorithm 1 produces them, in object coordinates (mesh 0..100)."""
    out = {}
    # Early: particles spread uniformly over a +-15 square on a bumpy surface, far from the origin.
    xy = rng.uniform(-15, 15, size=(B, K, 2)) + 50.0
    z = 5.0 + 5.0 * np.sin(xy[..., :1] / 7.0) * np.cos(xy[..., 1:] / 5.0)
    s = np.concatenate([xy, z], axis=-1)
    logw = -0.5 * ((s[..., 0] - 50.0 - rng.normal(0, 5, (B, 1))) / 4.0) ** 2
    out["early (+-15 square, 1 contact)"] = (s, np.exp(logw - logw.max(-1, keepdims=True)))
    # Mid: a few modes of std ~0.5, unequal weights spanning several decades.
    modes = rng.uniform(40, 60, size=(B, 3, 3))
    lab = rng.integers(0, 3, size=(B, K))
    s = np.take_along_axis(modes, lab[..., None], axis=1) + rng.normal(0, 0.5, (B, K, 3))
    w = np.exp(rng.normal(0, 2.0, (B, K)))
    out["mid (3 modes, std 0.5)"] = (s, w)
    # Late: one tight mode of std 0.1 (below the kernel width), far from the origin.
    s = np.array([70.0, 30.0, 8.0]) + rng.normal(0, 0.1, (B, K, 3))
    out["late (1 mode, std 0.1)"] = (s, rng.uniform(0.1, 1.0, (B, K)))
    # Just resampled: ~100 distinct parents, copies roughened by 0.02 jitter, equal weights.
    parents = rng.normal(0, 1.0, (B, 100, 3)) + np.array([20.0, 80.0, 5.0])
    pick = rng.integers(0, 100, size=(B, K))
    s = np.take_along_axis(parents, pick[..., None], axis=1) + rng.normal(0, 0.02, (B, K, 3))
    out["resampled (copies, jitter 0.02)"] = (s, np.ones((B, K)))
    return out


def main() -> None:
    rng = np.random.default_rng(0)
    print("max |H_kernel - H_dense| (nats) over a batch of 50 sets x 320 particles, 3D")
    for name, (s, w) in motion_selection_batches(rng).items():
        for n, sigma in [(2.0, 0.25), (2.0, 0.3), (0.5, 0.25), (0.5, 0.3)]:
            ref = dense_kde_entropy(s, w, n, sigma)
            got = kde_entropy(s, w, n=n, sigma=sigma)
            print(
                f"  {name:32s} n={n:3.1f} sigma={sigma:4.2f}: {np.max(np.abs(got - ref)):.1e}"
                f"   (spread of H over the batch {np.ptp(ref):.2f})"
            )
    print("Fig. 2 test distributions, 2D, 4000 particles")
    worst = 0.0
    for method in (sample_method_one, sample_method_two):
        for l, eps in [(10, 0.2), (10, 1.0), (10, 2.5), (0, 1), (20, 1)]:
            s, w = method(np.random.default_rng(1), 4000, l, eps)
            w = np.ones(len(s)) if w is None else w
            for n in (2.0, 0.5):
                d = abs(kde_entropy(s, w, n=n) - dense_kde_entropy(s, w, n, 0.25)[0])
                worst = max(worst, float(d))
    print(f"  max |H_kernel - H_dense| = {worst:.1e}")

    s, w = motion_selection_batches(rng)["mid (3 modes, std 0.5)"]
    Sigma = np.broadcast_to(np.eye(3) * 1e-3, s.shape[:-1] + (3, 3)).copy()
    for label, fn in [
        ("kde n=2", lambda: kde_entropy(s, w)),
        ("kde n=0.5", lambda: kde_entropy(s, w, n=0.5)),
        ("kde n=0.7 (pow)", lambda: kde_entropy(s, w, n=0.7)),
        ("dense numpy n=2 (reference)", lambda: dense_kde_entropy(s, w, 2.0, 0.25)),
        ("gauss", lambda: gauss_entropy(s, w)),
        ("rbpf kde + angular", lambda: rbpf_entropy(s, w, Sigma, "kde")),
    ]:
        fn()
        reps = 20
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        print(f"  {label:30s} {1e3 * (time.perf_counter() - t0) / reps:7.2f} ms per 50 x 320 batch")


if __name__ == "__main__":
    main()
