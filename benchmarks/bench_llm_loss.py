"""TRGGRPOLoss against TorchRL's GRPOLoss, per batch, forward and backward, one thread.

The policy is a tiny Qwen2 (``experiments/tiny_lm.py``: 2 layers, width 64, random
weights, a byte-level BPE tokenizer trained here) behind TorchRL's
``TransformersWrapper(input_mode="history")``; the batch is 16 conversations of about
200 tokens each (a few thousand tokens), scored once by the same model as the stored
inference log-probabilities, then by a perturbed copy as the policy being trained.
Printed, each as a ratio to ``GRPOLoss`` on the same batch (interleaved rounds; the
fastest round of each, as noise on a shared VM only adds time, and the median of the
per-round ratios):

* ``TRGGRPOLoss`` with ``delta="auto"`` (the per-batch rule) and with a fixed delta;
* the same with ``log_statistics=True``.

    python benchmarks/bench_llm_loss.py [--rounds 7]

``--quick`` (what ``.ci/run`` runs): two rounds of two calls; it checks that the script
runs, its ratios mean little. Needs the ``llm`` extra.
"""

from __future__ import annotations

import argparse
import copy
import random
import statistics
import time

import torch
from torchrl.modules.llm import TransformersWrapper
from torchrl.objectives.llm.grpo import GRPOLoss

from torchrl_trgppo.experiments.tiny_lm import build_tokenizer, chat_batch, tiny_causal_lm
from torchrl_trgppo.llm import TRGGRPOLoss

WORDS = "the a one two three red blue sea sky go stop yes no add sum of is and then".split()


def make_batch(sequences: int, words: int, seed: int = 0):
    rng = random.Random(seed)
    prompts = [" ".join(rng.choices(WORDS, k=8)) + "?" for _ in range(sequences)]
    responses = [" ".join(rng.choices(WORDS, k=words)) + "." for _ in range(sequences)]
    tokenizer = build_tokenizer(prompts + responses)
    model = tiny_causal_lm(len(tokenizer), hidden=64, heads=4, seed=seed)
    scorer = TransformersWrapper(
        model, tokenizer=tokenizer, generate=False, pad_output=True, input_mode="history"
    )
    with torch.no_grad():
        data = scorer(chat_batch(prompts, responses))
    tokens = data.get(("tokens", "full"), as_padded_tensor=True)
    reward = torch.randn(sequences, generator=torch.Generator().manual_seed(seed))
    data["advantage"] = reward.view(-1, 1, 1).expand(*tokens.shape, 1).clone()
    policy_model = copy.deepcopy(model)
    with torch.no_grad():
        for param in policy_model.parameters():
            param.add_(torch.randn_like(param) * 0.05)
    policy = TransformersWrapper(
        policy_model, tokenizer=tokenizer, generate=False, pad_output=True, input_mode="history"
    )
    return policy, data, int(data.get(("masks", "all_assistant_mask"), as_padded_tensor=True).sum())


def time_calls(loss, data, calls: int) -> float:
    start = time.perf_counter()
    for _ in range(calls):
        out = loss(data)
        out.loss_objective.backward()
    return (time.perf_counter() - start) / calls


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description="TRGGRPOLoss vs GRPOLoss per batch")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--calls", type=int, default=5, help="batches per round")
    parser.add_argument("--sequences", type=int, default=16)
    parser.add_argument("--words", type=int, default=60, help="words per response")
    parser.add_argument("--quick", action="store_true", help="2 rounds of 2 calls (CI)")
    args = parser.parse_args(argv)
    if args.quick:
        args.rounds, args.calls, args.sequences, args.words = 2, 2, 4, 10
    torch.set_num_threads(1)
    policy, data, response_tokens = make_batch(args.sequences, args.words)
    common = {"clip_epsilon": 0.2, "masking_strategy": "rlhf"}
    cases = {
        "GRPOLoss": GRPOLoss(policy, **common),
        "TRGGRPOLoss": TRGGRPOLoss(policy, **common),
        "TRGGRPOLoss, delta=0.02": TRGGRPOLoss(policy, delta=0.02, **common),
        "TRGGRPOLoss, log_statistics=True": TRGGRPOLoss(policy, log_statistics=True, **common),
    }
    for loss in cases.values():  # warm-up
        time_calls(loss, data, 1)
    times = {name: [] for name in cases}
    for _ in range(args.rounds):
        for name, loss in cases.items():
            times[name].append(time_calls(loss, data, args.calls))
    tokens = data.get(("tokens", "full"), as_padded_tensor=True).numel()
    print(
        f"tiny Qwen2 (2 layers, width 64), one thread, {args.sequences} conversations, "
        f"{tokens} tokens ({response_tokens} assistant tokens), forward + backward, "
        f"min of {args.rounds} rounds"
    )
    base = min(times["GRPOLoss"])
    print("| loss | ms per batch | ratio to GRPOLoss (fastest) | median per-round ratio | goal |")
    print("|---|---|---|---|---|")
    for name, t in times.items():
        paired = statistics.median(a / b for a, b in zip(t, times["GRPOLoss"]))
        goal = "<= 1.05" if name == "TRGGRPOLoss" else ""
        print(f"| {name} | {min(t) * 1e3:.2f} | {min(t) / base:.3f} | {paired:.3f} | {goal} |")


if __name__ == "__main__":
    main()
