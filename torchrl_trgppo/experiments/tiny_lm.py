"""A tokenizer and a language model small enough for these CPUs, built locally (no model
hub): what the token-policy tests, the benchmark and the LLM experiment run on.

TorchRL 0.15's ``TransformersWrapper`` scores and generates with ``transformers`` models
of the Qwen2, Llama and OPT classes in ``input_mode="history"`` (GPT-2's forward rejects
the cache object the wrapper passes); the chat template is TorchRL's own Qwen template,
which marks the assistant's tokens (``{% generation %}``) for ``masking_strategy="rlhf"``.
Needs the ``llm`` extra (``pip install "torchrl-trgppo[llm]"``).
"""

from __future__ import annotations

from collections.abc import Iterable

import torch

#: the special tokens of TorchRL's Qwen chat template
SPECIAL_TOKENS = ("<|endoftext|>", "<|im_start|>", "<|im_end|>")


def build_tokenizer(texts: Iterable[str], vocab_size: int = 400):
    """A byte-level BPE tokenizer trained on ``texts`` (any text encodes: every byte is
    in its alphabet), wrapped as a ``transformers`` fast tokenizer with TorchRL's Qwen
    chat template, ``<|im_end|>`` as its end of sequence and ``<|endoftext|>`` as its
    padding.

    It stands in for ``AutoTokenizer.from_pretrained`` where the hub cannot be reached:
    TorchRL's own LLM tests pass with it patched in (docs/llm.rst says how).
    """
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from torchrl.data.llm.history import _CHAT_TEMPLATES
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=list(SPECIAL_TOKENS),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(list(texts), trainer)
    out = PreTrainedTokenizerFast(
        tokenizer_object=tok, eos_token="<|im_end|>", pad_token="<|endoftext|>"
    )
    out.chat_template = _CHAT_TEMPLATES["qwen"]
    # TorchRL picks a chat template by the name; this one is Qwen's
    out.name_or_path = "local/qwen-template"
    return out


def tiny_causal_lm(
    vocab_size: int,
    hidden: int = 64,
    layers: int = 2,
    heads: int = 4,
    max_positions: int = 512,
    seed: int = 0,
):
    """A Qwen2 causal language model from its config, random weights (``seed``), in eval
    mode (TorchRL's GRPO note: train/eval mismatches break the importance ratio)."""
    from transformers import Qwen2Config, Qwen2ForCausalLM

    config = Qwen2Config(
        vocab_size=vocab_size,
        hidden_size=hidden,
        intermediate_size=2 * hidden,
        num_hidden_layers=layers,
        num_attention_heads=heads,
        num_key_value_heads=heads,
        max_position_embeddings=max_positions,
        tie_word_embeddings=True,
    )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = Qwen2ForCausalLM(config)
    return model.eval()


def chat_batch(prompts: list[str], responses: list[str]):
    """A ``TensorDict`` of ``ChatHistory`` entries (prompt, response and the full
    conversation) for ``TransformersWrapper(input_mode="history")``."""
    from tensordict import TensorDict, lazy_stack
    from torchrl.data.llm import History
    from torchrl.modules.llm.policies.common import ChatHistory

    if len(prompts) != len(responses):
        raise ValueError(f"{len(prompts)} prompts but {len(responses)} responses.")
    items = []
    for prompt, response in zip(prompts, responses):
        p = History(role=["user"], content=[prompt], batch_size=(1,))
        r = History(role=["assistant"], content=[response], batch_size=(1,))
        items.append(ChatHistory(prompt=p, response=r, full=p.extend(r, inplace=False)))
    return TensorDict(history=lazy_stack(items), batch_size=(len(items),))
