"""GRPO, DAPO and TRG-GRPO on the digit-sum task (issue 39), every seed, then the report.

    python examples/llm.py seeds=10 hydra.run.dir=DIR

Writes ``DIR/<algo>/seed_<k>/`` (metrics.csv, summary.json, checkpoint.pt), then
``DIR/summary.json``, ``DIR/README.md`` and the figures. Needs the ``llm`` extra.
"""

from torchrl_trgppo.experiments.cli import llm_main

if __name__ == "__main__":
    llm_main()
