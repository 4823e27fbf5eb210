"""examples/custom_pipeline.py learns: returns an untrained policy never reaches.

Calibrated on 2 cores at 20480 frames (seeds 0, 1, 2): CartPole-v1 296, 142, 402 and
InvertedPendulum-v5 105, 132, 187 against about 22 and 5-10 for a random policy. The
thresholds leave a wide margin either way.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))

from custom_pipeline import train


@pytest.mark.slow
@pytest.mark.parametrize(
    "env_name,threshold", [("CartPole-v1", 75.0), ("InvertedPendulum-v5", 40.0)]
)
def test_custom_pipeline_learns(env_name, threshold):
    final = train(env_name, frames=20480, seed=0, log_every=1000)
    assert final > threshold
