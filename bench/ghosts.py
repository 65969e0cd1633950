"""Worst-case ghost-to-signal ratio of the Kaiser-Bessel gridding filter, per (sigma, w), at
Beatty's beta and at the best beta of a sweep (1D analysis; the 3D worst case is the same ratio).

    python -m bench.ghosts
"""

from __future__ import annotations

import numpy as np

from bench import common  # noqa: F401  (puts the repo on sys.path)
from fvr_numba.filters import Filter, beatty_beta, phi_hat


def worst(sigma: float, w: int, beta: float) -> float:
    f = Filter(sigma, w, beta)
    xi = np.linspace(0, 1 / (2 * sigma), 200)
    aliased = sum(np.abs(phi_hat(xi + m, f)) for m in (-3, -2, -1, 1, 2, 3))
    return float((aliased / np.abs(phi_hat(xi, f))).max())


def main():
    rows = []
    for sigma in (1.25, 1.5, 2.0):
        for w in range(3, 9):
            bb = beatty_beta(sigma, w)
            betas = np.linspace(0.5 * bb, 1.6 * bb, 300)
            errs = [worst(sigma, w, b) for b in betas]
            i = int(np.argmin(errs))
            rows.append(
                dict(
                    sigma=sigma,
                    w=w,
                    beatty_beta=bb,
                    beatty_db=20 * np.log10(worst(sigma, w, bb)),
                    best_beta=float(betas[i]),
                    best_db=20 * np.log10(errs[i]),
                )
            )
    common.save("ghosts", {"rows": rows})
    print(common.table(rows, ["sigma", "w", "beatty_beta", "beatty_db", "best_beta", "best_db"]))


if __name__ == "__main__":
    main()
