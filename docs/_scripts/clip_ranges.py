"""Draws the overview figure from the package's own functions (run by conf.py at build)."""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from torchrl_trgppo import (
    discrete_log_bounds,
    gaussian_delta_from_epsilon,
    gaussian_log_bounds,
    truncate_log_bounds,
)

EPS = 0.2


def main(out: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), dpi=120)
    p = torch.logspace(-3, 0, 400, dtype=torch.float64)
    for delta, style in ((0.01, "-"), (0.03, "--")):
        low, high = truncate_log_bounds(*discrete_log_bounds(p.log(), delta), EPS)
        axes[0].plot(p, high.exp(), style, c="C0", label=f"TRGPPO u, delta={delta}")
        axes[0].plot(p, low.exp(), style, c="C1", label=f"TRGPPO l, delta={delta}")
    axes[0].axhline(1 + EPS, c="gray", lw=0.8)
    axes[0].axhline(1 - EPS, c="gray", lw=0.8, label="PPO, eps=0.2")
    axes[0].set_xscale("log")
    axes[0].set_ylim(0, 4)
    axes[0].set_xlabel("pi_old(a|s)")
    axes[0].set_ylabel("clipping range")
    axes[0].set_title("discrete actions", fontsize=9)
    axes[0].legend(fontsize=6)

    a = torch.linspace(-4, 4, 401, dtype=torch.float64)
    for d, c in ((1, "C0"), (6, "C2")):
        delta = gaussian_delta_from_epsilon(EPS, d)
        z = torch.zeros(len(a), d, dtype=torch.float64)
        z[:, 0] = a  # one action component away from the mode, the others at it
        low, high = truncate_log_bounds(*gaussian_log_bounds(z, delta), EPS)
        _, iso_high = truncate_log_bounds(*gaussian_log_bounds(z, delta, "isotropic"), EPS)
        axes[1].plot(a, high.exp(), c=c, label=f"exact u, d={d}")
        axes[1].plot(a, low.exp(), c=c, ls=":", label=f"exact l, d={d}")
        if d > 1:
            axes[1].plot(a, iso_high.exp(), c=c, ls="--", label=f"isotropic u, d={d}")
            ref = gaussian_delta_from_epsilon(EPS, d, rule="reference")
            ref_low, ref_high = gaussian_log_bounds(z, ref, "reference")  # untruncated
            axes[1].plot(a, ref_high.exp(), c="C3", ls="-.", label=f"released code u, d={d}")
            axes[1].plot(a, ref_low.exp(), c="C3", ls=":", label=f"released code l, d={d}")
    axes[1].axhline(1 + EPS, c="gray", lw=0.8)
    axes[1].axhline(1 - EPS, c="gray", lw=0.8, label="PPO")
    axes[1].plot(a, torch.distributions.Normal(0, 1).log_prob(a).exp() * 2, c="k", lw=0.8,
                 label="pi_old (scaled)")  # fmt: skip
    axes[1].set_ylim(0, 6)
    axes[1].set_xlabel("whitened action z_1")
    axes[1].set_title("diagonal Gaussian, delta matched to eps at the mode", fontsize=9)
    axes[1].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("clip_ranges.png"))
