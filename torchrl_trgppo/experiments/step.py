"""One minibatch step of the update: the loss, its gradients, per-seed clipping, Adam.

:class:`MinibatchStep` is what the trainer calls 320 times per iteration (10 epochs of 32
minibatches of 64). With 64-unit MLPs and 64 samples the step is dispatch-bound, not
arithmetic-bound, so how it is run decides the update's speed:

* eager (``compile=false``): as TorchRL's scripts write it: ``loss(minibatch)``,
  ``backward()``, gradient clipping, ``optimizer.step()``;
* compiled (``compile=true``): the same step as **one graph**. The gradients come from
  ``torch.func.grad_and_value`` of the loss (``functional_call`` over the loss module's
  own parameters), the per-seed clipping scales them, and ``torch.optim.adam.adam`` (the
  functional form of ``torch.optim.Adam``, on the optimizer's own state) applies them,
  traced together by ``torch.compile`` under ``no_grad``. Compiling the loss alone and
  calling ``optimizer.step()`` leaves five graphs per step: ``Optimizer.step`` breaks
  the graph on purpose around itself (``torch/optim/optimizer.py``) and the fused Adam
  kernel is not traceable, and each graph's guards are checked on every call. One graph
  is about 2.4x faster than that and 5x faster than eager on HalfCheetah here
  (``benchmarks/bench_step.py``).

The two paths compute the same step (the test compares them to float tolerance); the
optimizer stays a ``torch.optim.Adam`` with its own state, so checkpoints are the same.
"""

from __future__ import annotations

import os
import re
import types

import torch
from torch import nn
from torch.func import functional_call, grad_and_value
from torch.optim.adam import adam

__all__ = [
    "MinibatchStep",
    "clip_grad_norm_per_seed_",
    "clipped_per_seed",
    "inductor_cache_per_capability",
    "seed_means",
    "step_guards",
]


def inductor_cache_per_capability() -> str | None:
    """Point inductor's on-disk cache at a folder of this CPU capability's own (the default
    folder with ``_avx512``, ``_avx2``, ... appended), unless ``TORCHINDUCTOR_CACHE_DIR``
    names another folder than the default (importing ``torch._dynamo`` sets it to the
    default); returns the folder, or ``None`` where the user's folder stays.

    torch 2.13's cache key leaves out the vector width inductor writes its CPU kernels for,
    which follows ``ATEN_CPU_CAPABILITY``: a graph cached by a run on an AVX-512 machine and
    loaded by one under ``ATEN_CPU_CAPABILITY=avx2`` builds the 16-wide kernel code with
    8-wide vectors (measured here: ``tests/test_loss.py``'s compiled loss 11% off, then a
    segmentation fault). One folder per ``torch.backends.cpu.get_cpu_capability()`` keeps
    them apart. Inductor reads the variable at its first compilation: call this before.
    """
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    default = os.path.abspath(default_cache_dir())
    folder = f"{default}_{torch.backends.cpu.get_cpu_capability().lower()}"
    if os.environ.get("TORCHINDUCTOR_CACHE_DIR", default) not in (default, folder):
        return None
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = folder
    return folder


def step_guards(entries) -> list[bool]:
    """The guards the compiled step keeps (``torch.compile``'s ``guard_filter_fn``): every
    tensor's (shape, dtype, strides; the parameters', the minibatch's, Adam's state's),
    the grad mode, and those on the call's arguments (the minibatch's type and keys, the
    state lists' lengths); it drops those on the step object's attributes (the TorchRL
    loss's module tree, the step's and Adam's constants) and on library globals (pytree
    registrations, functions).

    Why: Dynamo checks about two thousand guards before every call, most of them on the
    loss's modules and tensordict's and torch's globals; at 64-sample minibatches that is
    about a third of the step (measured here: 401-428 against 297-333 us per HalfCheetah
    step). What they protect does not change in a :class:`MinibatchStep`'s life: its graph bakes
    in the loss's settings and its own, once, and each step object has a graph of its own
    (:class:`MinibatchStep` compiles a copy of the function's code per object, since
    Dynamo keeps graphs per code object and no kept guard tells two steps apart). So a
    loss changed after its step is built needs a new step.
    """
    return [
        e.guard_type in ("TENSOR_MATCH", "GRAD_MODE")
        or (
            re.search(r"\b(minibatch|exp_avgs|exp_avg_sqs|steps)\b", e.name) is not None
            and re.search(r"\bself\b|__import__", e.name) is None
            and not e.is_global
        )
        for e in entries
    ]


def seed_means(out, num_seeds: int) -> dict[str, torch.Tensor]:
    """Each ``loss_*`` entry of a loss's output as ``[num_seeds]`` (the mean over each
    seed's own samples; a scalar loss is shared by the seeds), and each seed's clip
    fraction where the loss reports one."""
    means = {
        k: v.reshape(num_seeds, -1).mean(-1) if v.ndim else v.expand(num_seeds)
        for k, v in out.items()
        if k.startswith("loss_")
    }
    keys = out.keys()
    if "seed_clip_fraction" in keys:  # PerSeedClipFraction's, already [num_seeds]
        means["clip_fraction"] = out["seed_clip_fraction"]
    elif "clip_fraction" in keys:
        means["clip_fraction"] = out["clip_fraction"].expand(num_seeds)
    return means


def clipped_per_seed(grads: list[torch.Tensor], max_norm: float, num_seeds: int):
    """``clip_grad_norm_``'s scaling for each seed of stacked parameters on its own, out
    of place: seed ``k``'s gradients times ``min(1, max_norm / (|g_k| + 1e-6))`` with
    ``|g_k|`` the norm over its own gradients (every gradient carries the seed dimension
    first; with one seed this is ``clip_grad_norm_``).

    Returns:
        ``[num_seeds]``, each seed's gradient norm before clipping, and the scaled
        gradients.
    """
    n = num_seeds
    norms = torch.stack([torch.linalg.vector_norm(g.reshape(n, -1), dim=1) for g in grads])
    total = torch.linalg.vector_norm(norms, dim=0)
    coef = (max_norm / (total + 1e-6)).clamp(max=1.0)
    return total, [g * coef.reshape(n, *([1] * (g.ndim - 1))) for g in grads]


def clip_grad_norm_per_seed_(params: list[torch.Tensor], max_norm: float) -> torch.Tensor:
    """``torch.nn.utils.clip_grad_norm_`` for each seed of stacked parameters on its own,
    in place on ``p.grad`` (:func:`clipped_per_seed`), so one seed's huge gradient leaves
    the others' untouched.

    Returns:
        ``[N]``, each seed's gradient norm before clipping.
    """
    grads = [p.grad for p in params if p.grad is not None]
    total, scaled = clipped_per_seed(grads, max_norm, grads[0].shape[0])
    torch._foreach_copy_(grads, scaled)
    return total


class MinibatchStep:
    """One minibatch step: loss, gradients, per-seed clipping, Adam; eager or one graph.

    Each seed's loss is the mean over its own samples and their sum is differentiated, so
    seed ``k``'s gradient is exactly its solo gradient; gradients are clipped per seed.

    Args:
        loss: the loss module (its parameters are the ones trained).
        optim: a ``torch.optim.Adam`` over ``loss.parameters()``, one parameter group.
        num_seeds: the seed dimension every output carries.
        max_grad_norm: the clipping norm, per seed.
        compile: run the step as one ``torch.compile`` graph (the first call, which
            makes Adam's state, runs eagerly).

    Calling it with a ``[num_seeds, minibatch]`` TensorDict returns the seeds' losses
    and clip fractions (:func:`seed_means`) and their gradient norms before clipping.
    """

    def __init__(self, loss: nn.Module, optim: torch.optim.Optimizer, num_seeds: int,
                 max_grad_norm: float, compile: bool = False):  # fmt: skip
        self.loss, self.optim = loss, optim
        self.num_seeds, self.max_norm = int(num_seeds), float(max_grad_norm)
        named = list(loss.named_parameters())
        self.names, self.params = [k for k, _ in named], [p for _, p in named]
        self.graph = None
        if compile:
            groups = optim.param_groups
            if type(optim) is not torch.optim.Adam or len(groups) != 1 or groups[0]["amsgrad"]:
                raise TypeError("compile=true steps a torch.optim.Adam (amsgrad=False) with "
                                f"one parameter group, got {optim!r}.")  # fmt: skip
            # Adam's constants of the run, read once: the graph reads no param_groups
            # entry, whose values it would guard (and recompile on when they change)
            group = groups[0]
            self.adam_settings = {"beta1": group["betas"][0], "beta2": group["betas"][1],
                                  "weight_decay": group["weight_decay"], "eps": group["eps"],
                                  "maximize": group["maximize"]}  # fmt: skip
            # a tensor learning rate: the annealed value changes every iteration without
            # a recompilation (a Python float is a constant of the graph)
            self.lr = torch.tensor(float(group["lr"]))
            self.gradients = grad_and_value(self._total_loss, has_aux=True)
            inductor_cache_per_capability()
            # a code object of this step's own: Dynamo keeps its graphs per code object,
            # and the guards step_guards keeps do not tell two steps' settings apart
            code = MinibatchStep._graph_step.__code__.replace()
            own = types.MethodType(types.FunctionType(code, globals(), code.co_name), self)
            self.graph = torch.compile(own, options={"guard_filter_fn": step_guards})

    def __call__(self, minibatch) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        if self.graph is None or not self.optim.state:  # Adam makes its state in step()
            return self._eager_step(minibatch)
        self.lr.fill_(self.optim.param_groups[0]["lr"])
        # the optimizer's state tensors, looked up each call (a load_state_dict replaces them)
        states = [self.optim.state[p] for p in self.params]
        moments = [[s[k] for s in states] for k in ("exp_avg", "exp_avg_sq", "step")]
        with torch.no_grad():  # torch.func's gradient ignores an outer no_grad
            return self.graph(minibatch, *moments)

    def _eager_step(self, minibatch):
        out = self.loss(minibatch)
        means = seed_means(out, self.num_seeds)
        total = sum(v.sum() for k, v in means.items() if k.startswith("loss_"))
        self.optim.zero_grad(set_to_none=True)
        total.backward()
        if self.num_seeds == 1:  # the solo run, as TorchRL's scripts clip
            norm = nn.utils.clip_grad_norm_(self.params, self.max_norm, foreach=True)
        else:
            norm = clip_grad_norm_per_seed_(self.params, self.max_norm)
        self.optim.step()
        return _detached(means), norm.detach().reshape(-1).expand(self.num_seeds)

    def _total_loss(self, params: dict, minibatch):
        # tie_weights=False: LossModule.named_parameters has no remove_duplicate argument
        out = functional_call(self.loss, params, (minibatch,), tie_weights=False)
        means = seed_means(out, self.num_seeds)
        total = sum(v.sum() for k, v in means.items() if k.startswith("loss_"))
        return total, means

    def _graph_step(self, minibatch, exp_avgs, exp_avg_sqs, steps):
        grads, (_, means) = self.gradients(dict(zip(self.names, self.params)), minibatch)
        norm, grads = clipped_per_seed([grads[k] for k in self.names], self.max_norm,
                                       self.num_seeds)  # fmt: skip
        adam(self.params, grads, exp_avgs, exp_avg_sqs, [], steps, foreach=False,
             capturable=False, amsgrad=False, lr=self.lr, **self.adam_settings)  # fmt: skip
        return means, norm


def _detached(tensors: dict) -> dict:
    return {k: v.detach() for k, v in tensors.items()}
