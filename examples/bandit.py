"""The paper's bandit experiments: every algorithm on both bandits, with more seeds.

    python examples/bandit.py seeds=50 hydra.run.dir=DIR

Writes ``DIR/summary.json`` (trap rates with 95% intervals, Example 1's exploration
measure, the step-size x epochs sensitivity grid) and one PNG per bandit.
"""

from torchrl_trgppo.experiments.cli import bandit_main

if __name__ == "__main__":
    bandit_main()
