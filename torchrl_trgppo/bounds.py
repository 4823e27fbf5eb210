"""What ``KLToClip`` and ``TRGClipPPOLoss`` share: the old policy and its TRGPPO bounds.

Between the math (:mod:`torchrl_trgppo.kl2clip`, plain tensors) and the TorchRL modules
(:class:`~torchrl_trgppo.KLToClip`, :class:`~torchrl_trgppo.TRGClipPPOLoss`), which both
call it through one entry point and import nothing from each other:

* :class:`BoundsSettings` -- the TRGPPO settings, checked once;
* :class:`BoundsSource` -- built once per actor; ``source(tensordict, keys, clip_epsilon)``
  returns the :class:`Bounds` of a batch: read from the data and checked, or computed from
  the stored old policy (``delta="auto"`` resolved, truncated and annealed as the settings
  say);
* :meth:`Bounds.statistics` and :func:`bound_statistics` -- the clipping-range and KL
  statistics, for the loss and for a trainer alike.

The rest are the parts it is built from, public for users who compose their own:
reading a policy's distribution (its Gaussian parts, the whitened action), rebuilding the
old distribution from stored parameters, resolving ``delta="auto"``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import zlib
from collections.abc import Callable
from dataclasses import InitVar, dataclass, field

import torch
from tensordict import TensorDictBase
from tensordict.nn import (
    CompositeDistribution,
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
)
from tensordict.utils import NestedKey
from torch import distributions as D
from torchrl.modules.distributions import (
    IndependentNormal,
    MaskedOneHotCategorical,
    OneHotCategorical,
    OneHotOrdinal,
    TanhNormal,
)
from torchrl.modules.distributions.truncated_normal import (
    TruncatedNormal as TruncatedNormalBase,
)

from torchrl_trgppo.families import (
    BetaHead,
    CategoricalHead,
    DirichletHead,
    GammaHead,
    GaussianHead,
    TruncatedNormalHead,
    segment_log_bounds,
    segment_needed_kl,
    truncated_normal_kl,
)
from torchrl_trgppo.kl2clip import (
    DELTA_SIDES,
    GAUSSIAN_METHODS,
    check_clip_epsilon,
    composite_delta_from_epsilon,
    composite_log_bounds,
    discrete_delta_from_epsilon,
    discrete_log_bounds,
    gaussian_delta_from_epsilon,
    gaussian_log_bounds,
    gaussian_log_ratios,
    host_sides,
    is_tensor_epsilon,
    log_epsilon_sides,
    truncate_log_bounds,
    truncation_limits,
)

__all__ = [
    "EPSILON_SETTINGS",
    "RECORD_FIELDS",
    "STATISTICS",
    "STORED_BOUNDS",
    "Bounds",
    "BoundsAttributes",
    "BoundsSettings",
    "BoundsSource",
    "StoredGaussian",
    "anneal_log_bounds",
    "bound_statistics",
    "check_advantage",
    "check_epsilon_setting",
    "check_seed_dims",
    "check_trgppo_settings",
    "composite_batch_shape",
    "composite_heads",
    "composite_trgppo_log_bounds",
    "default_truncate",
    "diag_gaussian_kl",
    "gaussian_auto_delta",
    "gaussian_auto_delta_max",
    "gaussian_parts",
    "gaussian_sample_log_bounds",
    "is_discrete",
    "is_multi_binary",
    "is_segment_family",
    "needs_advantage",
    "old_distribution",
    "policy_kl",
    "prob_module",
    "resolve_delta",
    "segment_head",
    "segment_trgppo_log_bounds",
    "squash_limits",
    "stored_gaussian",
    "stored_gaussian_params",
    "trgppo_log_bounds",
    "unwrap",
    "whiten",
    "whiten_action",
]

_DISCRETE = (D.Categorical, D.OneHotCategorical, D.Bernoulli)
# the families solved along the segment by torchrl_trgppo.families (Newton maps);
# TorchRL's TruncatedNormal is an Independent of TruncatedNormalBase
_SEGMENT_FAMILIES = (D.Beta, D.Dirichlet, D.Gamma, TruncatedNormalBase)
_FAMILIES_DOC = "docs/math.rst, 'Adding a family'"
# what a loss does with bounds already in the data (BoundsSettings.stored_bounds)
STORED_BOUNDS = ("check", "use")
# the settings a bounds record holds, in its order (BoundsSource.record)
RECORD_FIELDS = (
    "policy", "method", "delta", "delta_side", "clip_epsilon_low", "clip_epsilon_high",
    "anneal_factor", "truncate",
)  # fmt: skip
# a policy's distribution class by the CRC-32 of its name, for the messages
_RECORDED_CLASSES: dict[float, str] = {}


def is_discrete(dist: D.Distribution) -> bool:
    """Whether TRGPPO treats ``dist`` as a categorical policy (bounds from log-prob only):
    ``Categorical``, ``OneHotCategorical`` (and their masked and ordinal subclasses) and a
    ``Bernoulli`` (two actions per coordinate, each coordinate its own ratio)."""
    return isinstance(dist, _DISCRETE)


def unwrap(dist: D.Distribution, action: torch.Tensor | None = None):
    """The base of ``dist`` below its ``Independent`` and ``TransformedDistribution``
    wrappers, and (with ``action``) the action mapped back to it through the transforms'
    inverses: ``(base, base_action)``. A bijection changes neither the ratio nor the KL,
    so a Beta rescaled to ``[low, high]`` by an ``AffineTransform`` has the Beta's range.
    Without ``action``, the base alone."""
    while isinstance(dist, (D.Independent, D.TransformedDistribution)):
        if isinstance(dist, D.TransformedDistribution) and action is not None:
            for transform in reversed(dist.transforms):
                action = transform.inv(action)
        dist = dist.base_dist
    return dist if action is None else (dist, action)


def is_multi_binary(dist: D.Distribution) -> bool:
    """Whether ``dist`` is an ``Independent(Bernoulli)``: multi-binary actions, one joint
    ratio, each coordinate a categorical head of the joint range."""
    return isinstance(dist, D.Independent) and isinstance(unwrap(dist), D.Bernoulli)


def is_segment_family(dist: D.Distribution) -> bool:
    """Whether ``dist`` (or the base below its ``Independent`` and
    ``TransformedDistribution`` wrappers, :func:`unwrap`) is a ``Beta``, ``Dirichlet``,
    ``Gamma`` or TorchRL's ``TruncatedNormal``, whose range :mod:`torchrl_trgppo.families`
    solves along the segment."""
    return isinstance(unwrap(dist), _SEGMENT_FAMILIES)


def _no_family(name: str, dist: D.Distribution) -> NotImplementedError:
    return NotImplementedError(
        f"TRGPPO has no clipping range for {name} of class {type(dist).__name__}: it "
        f"solves Normal, IndependentNormal, TanhNormal, Categorical, OneHotCategorical "
        f"(masked, ordinal), Bernoulli, Independent(Bernoulli), Beta, Dirichlet, Gamma and "
        f"TorchRL's TruncatedNormal policies and composites of them ({_FAMILIES_DOC}, "
        f"says how to add an exponential family). Use ClipPPOLoss for this policy, or one "
        f"of those classes."
    )


def segment_head(dist: D.Distribution, action: torch.Tensor, batch_shape: torch.Size):
    """The :mod:`torchrl_trgppo.families` head of a ``Beta``, ``Dirichlet``, ``Gamma`` or
    TorchRL's ``TruncatedNormal`` (or an ``Independent`` of one) at the taken ``action``,
    in float64, its coordinates
    flattened beyond ``batch_shape`` (each a further independent coordinate of the joint
    policy, as a composite's extra dimensions are)."""
    dtype = action.dtype if action.is_floating_point() else torch.float64
    base, action = unwrap(dist, action)

    def flat(x, event: int = 0):
        x = x.to(torch.float64)
        # the coordinates' count spelled out: -1 is ambiguous in an empty batch
        coords = math.prod(x.shape[len(batch_shape) : x.ndim - event])
        return x.reshape(*batch_shape, coords, *x.shape[x.ndim - event :])

    if isinstance(base, D.Beta):
        c1, c0, x = torch.broadcast_tensors(base.concentration1, base.concentration0, action)
        return BetaHead(flat(c1), flat(c0), flat(x), dtype)
    if isinstance(base, D.Gamma):
        k, b, x = torch.broadcast_tensors(base.concentration, base.rate, action)
        return GammaHead(flat(k), flat(b), flat(x), dtype)
    if isinstance(base, TruncatedNormalBase):
        # the support is _non_std_a/_non_std_b (base.support is the standardised one)
        parts = (base.loc, base.scale, base._non_std_a, base._non_std_b, action)
        return TruncatedNormalHead(*(flat(p) for p in torch.broadcast_tensors(*parts)))
    alpha, x = torch.broadcast_tensors(base.concentration, action)
    log_x = torch.log(flat(x, 1).clamp_min(torch.finfo(dtype).tiny))
    return DirichletHead(flat(alpha, 1), log_x)


def _check_support(name: str, dist: D.Distribution, action: torch.Tensor) -> None:
    # one host read: the families' heads clamp the action into the support's interior,
    # which must not hide an action from elsewhere
    if action.device.type == "meta":
        return
    base, action = unwrap(dist, action)
    if isinstance(base, TruncatedNormalBase):
        _check_truncated_normal(name, base, action)
        return
    params = [getattr(base, k) for k in ("concentration", "concentration0", "concentration1",
                                         "rate") if hasattr(base, k)]  # fmt: skip
    ok = bool(base.support.check(action).all()) and all(
        bool((torch.isfinite(p) & (p > 0)).all()) for p in params
    )
    if not ok:
        raise ValueError(
            f"the stored action or parameters of {name} ({type(base).__name__}) are not "
            f"valid: an action outside the support {base.support}, or a concentration or "
            f"rate that is not positive and finite."
        )


def _check_truncated_normal(name: str, base: TruncatedNormalBase, action: torch.Tensor):
    low, high = base._non_std_a, base._non_std_b
    finite = torch.isfinite(base.loc) & torch.isfinite(base.scale) & (base.scale > 0)
    ok = bool(finite.all()) and bool(((action >= low) & (action <= high)).all())
    if not ok:
        raise ValueError(
            f"the stored action or parameters of {name} (TruncatedNormal) are not valid: "
            f"an action outside its support [low, high], or a loc or scale that is not "
            f"finite (scale positive)."
        )


def gaussian_parts(dist: D.Distribution):
    """(loc, scale, squash) of a diagonal Gaussian, squash = the TanhNormal or None."""
    squash = None
    base = dist
    if isinstance(dist, TanhNormal):
        squash = dist
        base = dist.base_dist
    if isinstance(base, D.Independent):
        base = base.base_dist
    if isinstance(base, D.Normal):
        return base.loc, base.scale, squash
    raise _no_family("the policy", dist)


def whiten_action(dist: D.Distribution, action: torch.Tensor) -> torch.Tensor:
    """The whitened pre-squash action ``z = (x - loc) / scale`` of a Gaussian policy.

    For TorchRL's ``TanhNormal`` the action is first mapped back from ``[low, high]`` to
    ``(-1, 1)`` and un-squashed with ``atanh`` in float64. An action stored exactly at a
    limit (tanh saturated in the action's dtype) is pulled in by one unit of that dtype's
    precision, the most the stored action can tell about ``x``.

    Args:
        dist: the old policy's distribution, batch shape ``B`` and event shape ``[d]``
            (or a ``Normal`` of shape ``B + [d]``).
        action: the stored action, shape ``B + [d]``.

    Returns:
        ``z`` of shape ``B + [d]`` in ``action``'s dtype.
    """
    loc, scale, squash = gaussian_parts(dist)
    if squash is None:
        return whiten(action, loc, scale).to(action.dtype)
    limits = squash_limits(squash.low, squash.high, action.device)
    return whiten(action, loc, scale, squash=True, limits=limits).to(action.dtype)


def squash_limits(low, high, device=None):
    """``(mid, half)`` of a tanh squash to ``[low, high]``, float64, or None for (-1, 1).

    Numbers stay numbers (an op with a number costs no tensor), tensors become float64.
    """
    if not isinstance(low, torch.Tensor) and not isinstance(high, torch.Tensor):
        low, high = float(low), float(high)
        if low == -1.0 and high == 1.0:
            return None
        return (high + low) / 2, (high - low) / 2
    low = torch.as_tensor(low, device=device).to(torch.float64)
    high = torch.as_tensor(high, device=device).to(torch.float64)
    if not torch.compiler.is_compiling() and bool(((low == -1) & (high == 1)).all()):
        return None
    return (high + low) / 2, (high - low) / 2


def whiten(
    action, loc, scale, squash: bool = False, limits=None, validate: bool = False
) -> torch.Tensor:
    """``z = (x - loc) / scale`` in float64, with ``x = atanh((action - mid) / half)``
    when the policy squashes (``limits = (mid, half)`` from :func:`squash_limits`, None
    for the squash to (-1, 1)) and ``x = action`` when it does not.

    An action outside the squash's ``[low, high]`` is taken at the bound (saturated);
    with ``validate`` such an action, and a ``scale`` that is not positive, give NaN
    instead, which the bounds' one finiteness check then refuses by name (no host read
    here). The common core of :func:`whiten_action` and of the loss's path that reads the
    stored ``loc``/``scale`` without building the distribution.
    """
    x = action.to(torch.float64)
    if limits is not None:
        x = (x - limits[0]) / limits[1]
    scale = scale.to(torch.float64)
    ok = scale > 0 if validate else None
    if squash:
        limit = 1 - torch.finfo(action.dtype).eps
        if validate:  # inside [-1, 1] up to the mapping's rounding
            ok = ok & (x.abs() <= 1 + 4 * torch.finfo(action.dtype).eps)
        x = torch.atanh(x.clamp(-limit, limit))
    z = (x - loc.to(torch.float64)) / scale
    return z if ok is None else torch.where(ok, z, math.nan)


def prob_module(actor) -> ProbabilisticTensorDictModule:
    if isinstance(actor, ProbabilisticTensorDictModule):
        return actor
    if isinstance(actor, ProbabilisticTensorDictSequential):
        for module in reversed(list(actor.modules())):
            if isinstance(module, ProbabilisticTensorDictModule):
                return module
    raise TypeError(
        f"actor_network must be a tensordict.nn ProbabilisticTensorDictModule or "
        f"ProbabilisticTensorDictSequential (e.g. torchrl's ProbabilisticActor); got "
        f"{type(actor).__name__}."
    )


@dataclass(frozen=True)
class StoredGaussian:
    """Where a Gaussian actor keeps its distribution parameters in the data.

    ``squash`` says whether the policy is a ``TanhNormal``; ``limits`` is its
    :func:`squash_limits` (None for the squash to (-1, 1)).
    """

    loc_key: NestedKey
    scale_key: NestedKey
    squash: bool
    limits: tuple | None


def stored_gaussian(actor) -> StoredGaussian | None:
    """The :class:`StoredGaussian` of ``actor``, or None where the stored parameters are
    not the distribution's own (any class but ``Normal``/``IndependentNormal``/
    ``TanhNormal``, or a ``TanhNormal`` with ``tanh_loc=True``, which transforms ``loc``).

    Read once per loss: building a ``TanhNormal`` per minibatch costs about as much as a
    fifth of the bounds themselves.
    """
    module = prob_module(actor)
    cls = getattr(module, "distribution_class", None)
    kwargs = getattr(module, "distribution_kwargs", None) or {}
    if cls not in (D.Normal, IndependentNormal, TanhNormal) or kwargs.get("tanh_loc", False):
        return None
    names = list(getattr(module, "dist_keys", []))
    if "loc" not in names or "scale" not in names:
        return None
    in_keys = list(module.in_keys)
    squash = cls is TanhNormal
    limits = None
    if squash:
        limits = squash_limits(kwargs.get("low", -1.0), kwargs.get("high", 1.0))
    return StoredGaussian(
        in_keys[names.index("loc")], in_keys[names.index("scale")], squash, limits
    )


def stored_gaussian_params(actor, tensordict: TensorDictBase, spec=None):
    """``(loc, scale)`` of the old diagonal Gaussian, read from ``tensordict`` without
    building the distribution, or None where ``actor`` has no :func:`stored_gaussian`
    spec or the data lacks them. ``spec``: the actor's spec, if already read.
    """
    spec = stored_gaussian(actor) if spec is None else spec
    if spec is None:
        return None
    keys = tensordict.keys(True)
    if spec.loc_key not in keys or spec.scale_key not in keys:
        return None
    return tensordict.get(spec.loc_key), tensordict.get(spec.scale_key)


def old_distribution(actor, tensordict: TensorDictBase) -> D.Distribution:
    """Rebuild the behaviour policy from the parameters stored in ``tensordict``.

    Uses the actor's last probabilistic module (its distribution class and keyword
    arguments) without running any network, so the result is the policy that collected
    the data, not the current one.

    Raises:
        KeyError: a distribution parameter the module reads is not in ``tensordict``.
    """
    module = prob_module(actor)
    missing = [key for key in module.in_keys if key not in tensordict.keys(True)]
    if missing:
        raise KeyError(
            f"TRGPPO needs the old policy's distribution parameters {missing} in the "
            f"tensordict (the in_keys of the actor's probabilistic module). Keep them in the "
            f"collected data (the collector does by default) or run KLToClip before they "
            f"are dropped."
        )
    return module.get_dist(tensordict)


def resolve_delta(
    delta,
    dist: D.Distribution,
    clip_epsilon: float | torch.Tensor,
    method: str,
    log_prob: torch.Tensor | None = None,
    advantage: torch.Tensor | None = None,
    delta_side: str = "upper",
    seed_dims: int = 0,
):
    """The numeric delta for ``delta="auto"`` (the paper's epsilon-matched rules) or as given.

    Discrete: the per-batch rule of Section 5.2 (needs ``log_prob`` and ``advantage``).
    Gaussian: the mode-matched rule of :func:`~torchrl_trgppo.gaussian_delta_from_epsilon`
    on ``delta_side`` (default ``"upper"``, ``u(0) = 1 + eps``, the side the authors
    chose), for ``KL(old || new)`` with ``method="exact"``/``"isotropic"`` and with the
    released code's formula for its reverse divergence with ``method="reference"``.

    ``seed_dims``: the number of leading batch dimensions that index independent runs
    (seeds); the per-batch discrete rule is then applied within each run, and the delta
    returned is shaped to broadcast against ``log_prob``.
    """
    if not (isinstance(delta, str) and delta == "auto"):
        return delta
    if is_discrete(dist):
        if advantage is None:
            raise KeyError(
                "delta='auto' for a categorical policy uses the paper's per-batch rule, "
                "which needs the advantage: run the value estimator (GAE) before "
                "KLToClip, or set a numeric delta."
            )
        if not seed_dims:
            # log_prob is checked where the bounds are computed (discrete_log_bounds)
            return discrete_delta_from_epsilon(log_prob, advantage, clip_epsilon, validate=False)
        runs = log_prob.shape[:seed_dims]
        per_run = discrete_delta_from_epsilon(
            log_prob.reshape(*runs, -1), advantage.reshape(*runs, -1), clip_epsilon, dim=-1,
            validate=False,
        )  # fmt: skip
        return per_run.reshape(*runs, *([1] * (log_prob.ndim - seed_dims)))
    action_dim = dist.event_shape[-1] if len(dist.event_shape) else dist.batch_shape[-1]
    return gaussian_auto_delta(clip_epsilon, int(action_dim), method, delta_side)


def gaussian_auto_delta(clip_epsilon, action_dim: int, method: str, delta_side: str = "upper"):
    """``delta="auto"`` for a Gaussian policy: the mode-matched rule of
    :func:`~torchrl_trgppo.gaussian_delta_from_epsilon` for the divergence ``method``
    solves (the released code's formula for ``method="reference"``)."""
    delta = gaussian_delta_from_epsilon(clip_epsilon, action_dim, delta_side, _auto_rule(method))
    if isinstance(delta, torch.Tensor) or delta > 0:
        return delta
    return torch.zeros((), dtype=torch.float64)  # eps annealed to 0: only tensors hold 0


def _auto_rule(method: str) -> str:
    return "reference" if method == "reference" else "consistent"


def gaussian_auto_delta_max(action_dim: int, method: str, delta_side: str = "upper"):
    """The largest delta the Gaussian epsilon rule gives for any ``eps < 1``, or None.

    On the upper side the rule is increasing in eps and finite at ``eps = 1`` (0.807
    for d = 1, 0.087 for d = 6): a bound known without reading a tensor eps, which picks
    the Newton steps when eps is a tensor (an accelerator's, or a compiled graph's). The
    lower side's rule grows without bound as eps -> 1: None.
    """
    if delta_side != "upper":
        return None
    return gaussian_delta_from_epsilon(1.0 - 1e-12, action_dim, delta_side, _auto_rule(method))


def check_anneal_factor(factor) -> float:
    """``factor`` as a float, or a ValueError naming it: a number in (0, 1]."""
    ok = isinstance(factor, (int, float)) and not isinstance(factor, bool)
    if not (ok and 0 < factor <= 1):
        raise ValueError(f"anneal_factor must lie in (0, 1], got {factor!r}.")
    return float(factor)


def anneal_log_bounds(
    log_low: torch.Tensor, log_high: torch.Tensor, factor: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Shrink a clipping range towards 1 in ratio space, as the released code's Atari runs.

    ``u <- 1 + (u - 1) f`` and ``l <- 1 - (1 - l) f`` with ``f`` the remaining share of
    training (``ppo2.py:499-500`` of the authors' code), in log space.

    Raises:
        ValueError: ``factor`` not a number in (0, 1] (NaN would give NaN bounds, a
            negative factor an inverted range, one above 1 a range wider than TRGPPO's).
    """
    check_anneal_factor(factor)
    if factor == 1.0:
        return log_low, log_high
    return torch.log1p(torch.expm1(log_low) * factor), torch.log1p(torch.expm1(log_high) * factor)


# --------------------------------------------------------------------------------------
# The settings, checked once
# --------------------------------------------------------------------------------------


def host_epsilon(clip_epsilon):
    """``clip_epsilon`` as a number where reading it costs no synchronisation (a CPU
    tensor, eager), else as given; a pair ``(low, high)`` side by side."""
    if isinstance(clip_epsilon, (tuple, list)):
        return tuple(host_epsilon(e) for e in clip_epsilon)
    if (
        isinstance(clip_epsilon, torch.Tensor)
        and clip_epsilon.device.type == "cpu"
        and not torch.compiler.is_compiling()
    ):
        # reading a CPU tensor synchronises nothing and saves a dozen tensor ops; on an
        # accelerator, or compiled, ClipPPOLoss's scheduled buffer stays a tensor
        return float(clip_epsilon)
    return clip_epsilon


def default_truncate(method: str, truncate: bool | None) -> bool:
    """``truncate=None`` means the paper's truncation, except for the released code's bounds."""
    if truncate is None:
        return method != "reference"
    if not isinstance(truncate, bool):
        raise ValueError(f"truncate must be True, False or None, got {truncate!r}.")
    return truncate


def check_seed_dims(seed_dims) -> int:
    """``seed_dims`` must be a non-negative integer."""
    if isinstance(seed_dims, bool) or not isinstance(seed_dims, int) or seed_dims < 0:
        raise ValueError(f"seed_dims must be a non-negative integer, got {seed_dims!r}.")
    return seed_dims


def check_trgppo_settings(delta, clip_epsilon, method, delta_side: str = "upper") -> None:
    """Fail early, naming the setting, on a bad delta, clip_epsilon, method or delta_side.

    ``clip_epsilon`` goes through :func:`~torchrl_trgppo.kl2clip.check_clip_epsilon`, the
    package's one check of it, with its value read here, at construction (a schedule may
    anneal it to 0 later); ``None`` skips it.
    """
    if isinstance(delta, str):
        if delta != "auto":
            raise ValueError(f"delta must be a positive number or 'auto', got {delta!r}.")
    elif isinstance(delta, torch.Tensor):
        # checked once here, at construction, so the forward needs no host read for it
        if not delta.is_floating_point() or not bool((torch.isfinite(delta) & (delta > 0)).all()):
            raise ValueError(f"delta must be positive and finite everywhere, got {delta!r}.")
    else:
        try:
            ok = not isinstance(delta, bool) and 0 < float(delta) < float("inf")
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ValueError(f"delta must be a positive number or 'auto', got {delta!r}.")
    if clip_epsilon is not None:
        check_clip_epsilon(clip_epsilon, read=True)
    if method not in GAUSSIAN_METHODS:
        raise ValueError(f"method must be one of {GAUSSIAN_METHODS}, got {method!r}.")
    if delta_side not in DELTA_SIDES:
        raise ValueError(f"delta_side must be one of {DELTA_SIDES}, got {delta_side!r}.")


@dataclass(frozen=True, eq=False)
class BoundsSettings:
    """TRGPPO's settings of the bounds, checked once, at construction, by name.

    Args:
        delta: the trust-region radius :math:`\\delta` (a positive number or tensor), or
            ``"auto"``: the paper's epsilon-matched rules (:func:`resolve_delta`).
        method: Gaussian bounds, ``"exact"``, ``"isotropic"`` or ``"reference"``
            (:func:`~torchrl_trgppo.gaussian_log_bounds`).
        delta_side: the side ``delta="auto"`` matches to PPO's at the mode (Gaussian).
        truncate: PPO's truncation of the range; ``None`` (resolved here): on, except
            for ``method="reference"``.
        anneal_factor: shrink the range towards 1 by this factor in ratio space, in
            (0, 1] (:func:`anneal_log_bounds`).
        validate: check the inputs for NaN/infinite values (one host read per batch).
        seed_dims: leading batch dimensions that index independent runs.
        stored_bounds: what a loss does with bounds already in the data: ``"check"``
            (the default) takes them only where the record ``KLToClip`` writes beside
            them (:meth:`BoundsSource.record`) says they were made with these settings
            and refuses them otherwise, naming both; ``"use"`` takes them as they are,
            whatever made them.
        clip_epsilon: PPO's :math:`\\epsilon` as the caller holds it, checked here (its
            value read once, at construction) and not kept: the caller passes its own,
            possibly scheduled, epsilon to every :class:`BoundsSource` call.

    ``dataclasses.replace(settings, anneal_factor=f)`` gives the same settings with
    another factor, checked again.
    """

    delta: float | torch.Tensor | str = "auto"
    method: str = "exact"
    delta_side: str = "upper"
    truncate: bool | None = None
    anneal_factor: float = 1.0
    validate: bool = True
    seed_dims: int = 0
    stored_bounds: str = "check"
    clip_epsilon: InitVar[float | torch.Tensor | None] = None

    def __post_init__(self, clip_epsilon):
        check_trgppo_settings(self.delta, clip_epsilon, self.method, self.delta_side)
        object.__setattr__(self, "truncate", default_truncate(self.method, self.truncate))
        object.__setattr__(self, "anneal_factor", check_anneal_factor(self.anneal_factor))
        if not isinstance(self.validate, bool):
            raise ValueError(f"validate must be True or False, got {self.validate!r}.")
        object.__setattr__(self, "seed_dims", check_seed_dims(self.seed_dims))
        if self.stored_bounds not in STORED_BOUNDS:
            raise ValueError(
                f"stored_bounds must be one of {STORED_BOUNDS}, got {self.stored_bounds!r}."
            )

    @property
    def auto(self) -> bool:
        return isinstance(self.delta, str)


# PPO's epsilon as the modules keep it: one value, or ClipPPOLoss's asymmetric pair
EPSILON_SETTINGS = ("clip_epsilon", "clip_epsilon_low", "clip_epsilon_high")


def check_epsilon_setting(name: str, value) -> None:
    """A module's ``clip_epsilon`` (or ``clip_epsilon_low``/``_high``) assigned after
    construction, checked as the constructor checks it (its value read: an assignment
    is rare, a bad value gives NaN bounds at the next batch)."""
    if value is None:
        return
    if name == "clip_epsilon_low":
        check_clip_epsilon((value, 0.0), read=True)
    elif name == "clip_epsilon_high":
        check_clip_epsilon((0.0, value), read=True)
    else:
        check_clip_epsilon(value, read=True)


def _setting_property(name: str) -> property:
    def get(self):
        return getattr(self.bounds_source.settings, name)

    def set_(self, value):
        source = self.bounds_source
        source.settings = dataclasses.replace(source.settings, **{name: value})

    return property(get, set_, doc=f"The bounds' ``{name}`` (:class:`BoundsSettings`).")


class BoundsAttributes:
    """The :class:`BoundsSettings` of a module's ``bounds_source`` as its attributes
    (``loss.delta``, ``kl_to_clip.anneal_factor = 0.5``, ...): read there, and set there
    by replacing the settings, which checks them again; PPO's epsilon
    (:data:`EPSILON_SETTINGS`) assigned there is checked too."""

    delta = _setting_property("delta")
    method = _setting_property("method")
    delta_side = _setting_property("delta_side")
    truncate = _setting_property("truncate")
    anneal_factor = _setting_property("anneal_factor")
    validate = _setting_property("validate")
    seed_dims = _setting_property("seed_dims")
    stored_bounds = _setting_property("stored_bounds")

    def __setattr__(self, name, value):
        # PPO's epsilon assigned after construction is checked as the constructor
        # checks it: a bad value would give NaN bounds at the next batch
        if name in EPSILON_SETTINGS:
            check_epsilon_setting(name, value)
        super().__setattr__(name, value)


# --------------------------------------------------------------------------------------
# The bounds of a batch of stored samples
# --------------------------------------------------------------------------------------


def trgppo_log_bounds(
    dist: D.Distribution,
    action: torch.Tensor,
    log_prob: torch.Tensor,
    delta,
    clip_epsilon: float | torch.Tensor,
    method: str = "exact",
    advantage: torch.Tensor | None = None,
    validate: bool = True,
    *,
    delta_side: str = "upper",
    truncate: bool = True,
    anneal_factor: float = 1.0,
    seed_dims: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """TRGPPO log clipping range (Eq. 3, and its truncation) for stored samples.

    Args:
        dist: the old (behaviour) policy, see :func:`old_distribution`.
        action: the stored action.
        log_prob: the stored :math:`\\log\\pi_{old}(a|s)`, batch shape ``B``.
        delta: a positive float or tensor, or ``"auto"`` (see :func:`resolve_delta`).
        clip_epsilon: PPO's :math:`\\epsilon`, used for the truncation and ``"auto"``.
        method: ``"exact"``, ``"isotropic"`` or ``"reference"`` (Gaussian policies only).
        advantage: needed by ``delta="auto"`` for categorical policies.
        validate: check inputs (one host synchronisation per call).
        delta_side: the side ``delta="auto"`` matches to PPO's at the mode (Gaussian).
        truncate: apply the paper's truncation to PPO's range (the released code does not).
        anneal_factor: shrink the range towards 1 by this factor in ratio space (the
            released code's Atari runs pass the remaining share of training).
        seed_dims: leading dimensions of ``B`` that index independent runs (seeds): the
            per-batch rule of ``delta="auto"`` for categorical policies is applied within
            each run; everything else is per sample already.

    Returns:
        ``(log_low, log_high)`` of shape ``B``.
    """
    clip_epsilon = host_epsilon(clip_epsilon)
    if validate and isinstance(delta, str) and is_discrete(dist):
        check_advantage(advantage)
    if is_segment_family(dist) or is_multi_binary(dist):  # checks its advantage itself
        if validate:
            _check_support("the policy", dist, action)
        return segment_trgppo_log_bounds(
            [(dist, action)], log_prob.shape, log_prob.dtype, delta, clip_epsilon,
            advantage, validate, truncate=truncate, anneal_factor=anneal_factor,
            seed_dims=seed_dims,
        )  # fmt: skip
    if not is_discrete(dist):
        loc, scale, squash = gaussian_parts(dist)
        limits = None if squash is None else squash_limits(squash.low, squash.high, loc.device)
        z = whiten(action, loc, scale, squash is not None, limits, validate)
        return _gaussian_bounds(
            z, log_prob, delta, clip_epsilon, method, delta_side, validate, truncate, anneal_factor
        )
    inner = unwrap(dist)
    one_hot = (D.OneHotCategorical, OneHotCategorical, MaskedOneHotCategorical, OneHotOrdinal)
    if validate and isinstance(inner, one_hot):
        # a one-hot policy: its action is the one-hot vector; an index there would be
        # read against the wrong shape by the loss's log-probability (TorchRL's one-hot
        # classes report an empty event shape: the logits give K)
        k = inner.logits.shape[-1]
        if action.shape[-1:] != (k,) or action.shape[:-1] != log_prob.shape:
            raise ValueError(
                f"a OneHotCategorical policy's action must be one-hot, [..., {k}], one per "
                f"log-probability {tuple(log_prob.shape)}; got an action of shape "
                f"{tuple(action.shape)} (an index? use Categorical for index actions, or "
                f"one-hot encode them)."
            )
    delta = resolve_delta(
        delta, dist, clip_epsilon, method, log_prob, advantage, delta_side, seed_dims
    )
    log_low, log_high = discrete_log_bounds(log_prob, delta, validate=validate)
    return _finish(log_low, log_high, clip_epsilon, truncate, anneal_factor)


def needs_advantage(dist: D.Distribution) -> bool:
    """Whether ``delta="auto"`` reads the advantage for ``dist``: the per-batch rules of
    categorical, multi-binary and segment-family policies (the Gaussian rule does not)."""
    return is_discrete(dist) or is_multi_binary(dist) or is_segment_family(dist)


def segment_trgppo_log_bounds(
    parts,
    batch_shape: torch.Size,
    dtype: torch.dtype,
    delta,
    clip_epsilon,
    advantage: torch.Tensor | None = None,
    validate: bool = True,
    *,
    z: torch.Tensor | None = None,
    log_prob: torch.Tensor | None = None,
    truncate: bool = True,
    anneal_factor: float = 1.0,
    seed_dims: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`trgppo_log_bounds` of a joint policy with ``Beta``, ``Dirichlet``, ``Gamma`` or
    multi-binary parts: one ``t`` along the segment for every head
    (:func:`~torchrl_trgppo.families.segment_log_bounds`).

    Args:
        parts: ``(distribution, action)`` pairs of the segment families' and the
            multi-binary heads.
        batch_shape: one bound per element of it; dtype: the bounds'.
        z: the whitened coordinates of the Gaussian heads, ``[*batch_shape, D]``.
        log_prob: the old log-probabilities of the categorical heads' taken actions,
            ``[*batch_shape, M]``.

    ``delta="auto"`` is the per-batch rule read sample by sample
    (:func:`~torchrl_trgppo.families.segment_needed_kl`), per run with ``seed_dims``,
    Gaussian coordinates at their mode as the composite rule takes them: no sample's
    range is narrower than PPO's on its advantage's side. Multi-binary heads alone (and
    with Gaussian and categorical ones) keep the exact composite solver
    (:func:`~torchrl_trgppo.kl2clip.composite_log_bounds`).
    """
    log_probs = [] if log_prob is None or not log_prob.shape[-1] else [log_prob]
    heads = []
    for dist, action in parts:
        if is_multi_binary(dist):
            lp = unwrap(dist).log_prob(action)
            log_probs.append(lp.reshape(*batch_shape, -1).to(torch.float64))
        else:
            heads.append(segment_head(dist, action, batch_shape))
    d = 0 if z is None else z.shape[-1]
    log_prob = torch.cat(log_probs, -1) if log_probs else None
    if not heads:  # multi-binary (with Gaussian and categorical heads): the exact solver
        empty = log_prob.new_zeros((*batch_shape, 0))
        z = empty if z is None else z
        return _composite_exact(
            z, log_prob, dtype, delta, clip_epsilon, advantage, validate, truncate,
            anneal_factor, seed_dims,
        )  # fmt: skip
    closed = ([GaussianHead(z)] if d else []) + (
        [CategoricalHead(log_prob)] if log_prob is not None else [])  # fmt: skip
    if isinstance(delta, str):
        if advantage is None:
            raise KeyError(
                "delta='auto' for a Beta, Dirichlet, Gamma, TruncatedNormal or multi-binary "
                "policy uses the per-batch rule, which needs the advantage: run the value "
                "estimator (GAE) first, or set a numeric delta."
            )
        if validate:
            check_advantage(advantage)
        if advantage.numel() != batch_shape.numel():
            # per-coordinate ratios (a Beta's log-prob not summed): the advantage
            # broadcasts against them as ClipPPOLoss broadcasts it
            advantage = advantage.expand(batch_shape)
        mode = [GaussianHead(torch.zeros_like(z))] if d else []
        rule_heads = mode + closed[1 if d else 0 :] + heads
        log_down, log_up = log_epsilon_sides(clip_epsilon, torch.float64)
        kl = segment_needed_kl(rule_heads, advantage, log_down, log_up)
        if seed_dims:
            runs = batch_shape[:seed_dims]
            delta = kl.reshape(*runs, -1).amax(-1)
            delta = delta.reshape(*runs, *([1] * (len(batch_shape) - seed_dims)))
        else:
            delta = kl.amax() if kl.numel() else kl.new_zeros(())
    log_low, log_high = segment_log_bounds(closed + heads, delta, validate=validate)
    return _finish(log_low.to(dtype), log_high.to(dtype), clip_epsilon, truncate, anneal_factor)


def _composite_exact(
    z, log_prob, dtype, delta, clip_epsilon, advantage, validate, truncate, anneal_factor,
    seed_dims, advantage_checked: bool = False,
):  # fmt: skip
    # Gaussian coordinates and categorical heads (M >= 1): composite_log_bounds, and
    # the composite epsilon rule for delta="auto"
    if isinstance(delta, str):
        if advantage is None:
            raise KeyError(
                "delta='auto' for a composite or multi-binary policy with categorical "
                "heads uses the per-batch rule, which needs the advantage: run the value "
                "estimator (GAE) first, or set a numeric delta."
            )
        if validate and not advantage_checked:
            check_advantage(advantage)
        rule = functools.partial(
            composite_delta_from_epsilon, gaussian_dims=z.shape[-1], dtype=dtype
        )
        delta = _per_run(rule, log_prob, advantage, clip_epsilon, seed_dims, heads=True)
    log_low, log_high = composite_log_bounds(z, log_prob, delta, validate=validate, dtype=dtype)
    return _finish(log_low, log_high, clip_epsilon, truncate, anneal_factor)


def _gaussian_bounds(
    z, log_prob, delta, clip_epsilon, method, delta_side, validate, truncate, anneal_factor
):
    # delta="auto" resolved for the action dimension; the rule's bound at eps -> 1 picks
    # the Newton steps of a tensor eps without reading it
    delta_max = None
    if isinstance(delta, str):
        d = z.shape[-1]
        delta = gaussian_auto_delta(clip_epsilon, d, method, delta_side)
        if not isinstance(clip_epsilon, (tuple, list)):  # a pair's high side may pass 1
            delta_max = gaussian_auto_delta_max(d, method, delta_side)
    return gaussian_sample_log_bounds(
        z, log_prob, delta, clip_epsilon, method, validate,
        truncate=truncate, anneal_factor=anneal_factor, delta_max=delta_max,
    )  # fmt: skip


def _finish(log_low, log_high, clip_epsilon, truncate: bool, anneal_factor: float):
    log_low, log_high = anneal_log_bounds(log_low, log_high, anneal_factor)
    if truncate:
        return truncate_log_bounds(log_low, log_high, clip_epsilon)
    return log_low, log_high


def gaussian_sample_log_bounds(
    z: torch.Tensor,
    log_prob: torch.Tensor,
    delta,
    clip_epsilon,
    method: str = "exact",
    validate: bool = True,
    *,
    truncate: bool = True,
    anneal_factor: float = 1.0,
    delta_max: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`trgppo_log_bounds` of a Gaussian policy from the whitened actions ``z``
    (:func:`whiten`), returned in ``log_prob``'s dtype; ``delta`` is numeric here
    (``delta_max``: see :func:`~torchrl_trgppo.gaussian_log_bounds`).

    With ``validate`` one host synchronisation checks ``z`` and ``log_prob`` together:
    the Gaussian bounds never read the log-prob, but a NaN there is a broken batch.
    """
    if validate and z.device.type != "meta":  # meta tensors have no values to check
        _check_finite_batch(z, log_prob)
    tensor_delta = isinstance(delta, torch.Tensor)
    if (
        truncate
        and anneal_factor == 1.0
        and not is_tensor_epsilon(clip_epsilon)
        and not torch.compiler.is_compiling()
    ):
        # the common case in three ops: cast, one clamp to PPO's sides (which also
        # keeps each side on its side of 0), split
        log_ratio = gaussian_log_ratios(z, delta, method, validate and tensor_delta, delta_max)
        _check_bounds_shape(log_ratio.shape[1:], log_prob.shape)
        sides = host_sides(clip_epsilon)
        lo, hi = truncation_limits(sides, log_prob.dtype, str(log_prob.device))
        view = (2, *([1] * log_prob.ndim))  # the stacked side dimension first
        log_ratio = log_ratio.to(log_prob.dtype).clamp(lo.view(view), hi.view(view))
        log_low, log_high = log_ratio.unbind(0)
        return log_low, log_high
    log_low, log_high = gaussian_log_bounds(
        z, delta, method, validate=validate and tensor_delta, delta_max=delta_max
    )
    _check_bounds_shape(log_low.shape, log_prob.shape)
    log_low, log_high = log_low.to(log_prob.dtype), log_high.to(log_prob.dtype)
    return _finish(log_low, log_high, clip_epsilon, truncate, anneal_factor)


def check_advantage(advantage) -> None:
    """The advantage a per-batch epsilon rule reads: floating-point and finite (one host
    read; the meta device is skipped), named as such rather than as the delta it
    becomes."""
    if advantage is None:
        return
    if not isinstance(advantage, torch.Tensor) or not advantage.is_floating_point():
        raise ValueError(
            f"the advantage must be a floating-point tensor, got "
            f"{getattr(advantage, 'dtype', type(advantage).__name__)}."
        )
    # a float64 sum is finite where every entry is (bar sums past 1e308: then the check
    # entry by entry decides), in two ops and one read
    if (
        advantage.device.type != "meta"
        and not math.isfinite(advantage.sum(dtype=torch.float64).item())
        and not bool(torch.isfinite(advantage).all())
    ):
        raise ValueError(
            "the advantage holds NaN or inf: delta='auto' reads it (the per-batch rule); "
            "check the value estimator's inputs (rewards, values)."
        )


def _check_bounds_shape(bounds_shape, log_prob_shape) -> None:
    if bounds_shape != log_prob_shape:
        raise ValueError(
            f"the Gaussian bounds have shape {tuple(bounds_shape)} but the stored "
            f"log-prob has shape {tuple(log_prob_shape)}: the policy's log-prob must sum "
            f"over the action dimension (use IndependentNormal/TanhNormal, or Normal "
            f"with a summed log-prob)."
        )


def _check_finite_batch(z: torch.Tensor, log_prob: torch.Tensor) -> None:
    if z.shape[:-1] != log_prob.shape:
        return  # reported, with both shapes, once the bounds are computed
    # one host read for both: a float64 sum of finite whitened actions and log-probs
    # (each below 1e39 in float32 terms) cannot overflow, a NaN or inf anywhere shows
    total = z.to(torch.float64).sum() + log_prob.sum(dtype=torch.float64)
    if not math.isfinite(float(total)):
        bad_z = not bool(torch.isfinite(z).all())
        raise ValueError(
            "the whitened action z = (x - loc) / scale holds NaN or inf: a NaN or inf in "
            "the stored action, loc or scale, a scale <= 0, or an action outside a "
            "TanhNormal's [low, high] (validate=False takes such an action at the bound)."
            if bad_z
            else "log_prob (the stored sample log-probability) holds NaN or inf."
        )


# --------------------------------------------------------------------------------------
# Composite (multi-head) policies
# --------------------------------------------------------------------------------------


def _event_batch_shape(dist: D.Distribution) -> torch.Size:
    # a torch Normal of shape B + [d] is one diagonal Gaussian of d coordinates, as the
    # single-head path reads it
    if isinstance(dist, D.Normal):
        return dist.batch_shape[:-1]
    return dist.batch_shape


def composite_batch_shape(dist: CompositeDistribution, advantage=None) -> torch.Size:
    """The shape of one bound per state-action of a composite policy: the advantage's
    (without its trailing 1) where given, as ``ClipPPOLoss`` shapes the ratio it clips;
    else the heads' common leading shape (a multi-agent head ``[*B, n_agents]`` among
    ``[*B]`` ones gives ``B``)."""
    if isinstance(advantage, torch.Tensor):
        return advantage.shape[:-1]
    shapes = [_event_batch_shape(head) for head in dist.dists.values()]
    common = []
    for sizes in zip(*shapes):
        if any(size != sizes[0] for size in sizes):
            break
        common.append(sizes[0])
    return torch.Size(common)


def composite_heads(
    dist: CompositeDistribution,
    tensordict: TensorDictBase,
    batch_shape: torch.Size,
    validate: bool = False,
    others: list | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The parts of a composite policy's samples that its TRGPPO bounds read.

    Every Gaussian head (``Normal``, ``IndependentNormal``, ``TanhNormal``) gives its
    whitened pre-squash actions (:func:`whiten_action`), every categorical head
    (``Categorical``, ``OneHotCategorical``, ``MaskedCategorical``) the old
    log-probability of its taken action, each flattened beyond ``batch_shape`` (the
    extra dimensions, e.g. agents, are further independent coordinates of the joint
    policy). With ``validate``, a scale that is not positive or a TanhNormal action
    outside its support gives NaN coordinates (see :func:`whiten`). The ``Beta``,
    ``Dirichlet``, ``Gamma`` and ``Independent(Bernoulli)`` heads are appended to
    ``others`` as ``(head, action)`` pairs where it is a list (the segment solver's
    parts, :func:`segment_trgppo_log_bounds`); without it they are refused.

    Returns:
        ``(z, log_prob)``: ``[*batch_shape, D]`` and ``[*batch_shape, M]``, the Gaussian
        coordinates and the categorical heads, either possibly empty, in float64.

    Raises:
        KeyError: a head's action is not in ``tensordict``.
        NotImplementedError: a head of another class.
    """
    zs, log_probs = [], []
    present = tensordict.keys(True)
    for name, head in dist.dists.items():
        if name not in present:
            raise KeyError(
                f"TRGPPO needs the action of the composite policy's head {name!r} in the "
                f"tensordict (its key in the distribution's name_map)."
            )
        action = tensordict.get(name)
        if is_discrete(head):
            inner = unwrap(head)
            index = isinstance(inner, D.Categorical) and not isinstance(
                inner, (OneHotCategorical, MaskedOneHotCategorical, OneHotOrdinal)
            )  # fmt: skip
            k = inner.logits.shape[-1]
            if validate and index and action.device.type != "cpu" and action.numel():
                # an accelerator reads an index out of range without an error: check first
                if bool(((action < 0) | (action >= k)).any()):
                    raise ValueError(_out_of_range(name, k, action))
            try:
                if (
                    type(head) is D.Categorical
                    and not action.is_floating_point()
                    and action.shape == head.logits.shape[:-1]
                ):  # its log_prob, without its support check (a tenth of the time)
                    lp = head.logits.gather(-1, action.long().unsqueeze(-1)).squeeze(-1)
                else:
                    lp = head.log_prob(action)
            except (IndexError, RuntimeError) as err:  # torch's bare index error on the CPU
                if index and bool(((action < 0) | (action >= k)).any()):
                    raise ValueError(_out_of_range(name, k, action)) from err
                raise
            log_probs.append(lp.reshape(*batch_shape, -1))
            continue
        if others is not None and (is_segment_family(head) or is_multi_binary(head)):
            if validate:
                _check_support(f"the composite policy's head {name!r}", head, action)
            others.append((head, action))
            continue
        try:
            loc, scale, squash = gaussian_parts(head)
        except NotImplementedError:
            raise _no_family(f"the composite policy's head {name!r}", head) from None
        limits = None if squash is None else squash_limits(squash.low, squash.high, loc.device)
        # float64, as the single-head path whitens: the bounds are solved in it
        z = whiten(action, loc, scale, squash is not None, limits, validate)
        zs.append(z.reshape(*batch_shape, -1))
    if not (zs and log_probs):
        like = (zs or log_probs or [tensordict.get(name)])[0]
        empty = like.new_zeros((*batch_shape, 0), dtype=torch.float64)
    z = (zs[0] if len(zs) == 1 else torch.cat(zs, -1)) if zs else empty
    if log_probs:
        log_prob = log_probs[0] if len(log_probs) == 1 else torch.cat(log_probs, -1)
        log_prob = log_prob.to(torch.float64)
    else:
        log_prob = empty
    return z, log_prob


def _out_of_range(name, k: int, action: torch.Tensor) -> str:
    return (
        f"the composite policy's head {name!r} has actions outside [0, {k}) (its {k} "
        f"categories): the minimum is {action.min().item()}, the maximum "
        f"{action.max().item()}."
    )


def bad_composite_head(dist: CompositeDistribution, tensordict: TensorDictBase) -> str | None:
    """The first head of ``dist`` whose coordinates the bounds read are not finite, named
    with what is wrong (``None`` if none): read only after a check of all the heads
    together failed, so that a good batch pays for one check, not one per head."""
    for name, head in dist.dists.items():
        action = tensordict.get(name)
        if is_discrete(head):
            values, what = head.log_prob(action), "log-probability of the taken action"
        elif is_segment_family(head) or is_multi_binary(head):
            continue  # checked by name where they are read (_check_support)
        else:
            loc, scale, squash = gaussian_parts(head)
            limits = None if squash is None else squash_limits(squash.low, squash.high,
                                                               loc.device)  # fmt: skip
            values = whiten(action, loc, scale, squash is not None, limits, True)
            what = "whitened action (x - loc) / scale"
        if not bool(torch.isfinite(values).all()):
            return (
                f"the composite policy's head {name!r}: its {what} holds NaN or infinite "
                f"entries (a NaN or infinite parameter or action, a scale that is not "
                f"positive, or an action outside the head's support)."
            )
    return None


def _heads_dtype(dist: CompositeDistribution) -> torch.dtype:
    # the bounds' dtype: the heads' parameters', as a single head's bounds take its
    # log-prob's
    dtypes = []
    for head in dist.dists.values():
        base = unwrap(head)
        if is_discrete(base):
            dtypes.append(base.logits.dtype)
        elif is_segment_family(base):
            dtypes.append(base.mean.dtype)
        else:
            dtypes.append(gaussian_parts(head)[0].dtype)
    return functools.reduce(torch.promote_types, dtypes)


def composite_trgppo_log_bounds(
    dist: CompositeDistribution,
    tensordict: TensorDictBase,
    delta,
    clip_epsilon,
    method: str = "exact",
    advantage: torch.Tensor | None = None,
    validate: bool = True,
    *,
    delta_side: str = "upper",
    truncate: bool = True,
    anneal_factor: float = 1.0,
    seed_dims: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`trgppo_log_bounds` of a composite (multi-head) policy: the joint range.

    The heads are independent given the state: the ratio ``ClipPPOLoss`` clips is the
    product of the heads' and the per-state KL the sum of theirs, so the range is
    :func:`~torchrl_trgppo.kl2clip.composite_log_bounds`' (one Lagrange multiplier for
    every head). Gaussian heads alone form one diagonal Gaussian of all their
    coordinates (every ``method`` then applies, and ``delta="auto"`` is the Gaussian
    rule for that dimension); one categorical head alone is that head's bound. Mixed
    heads need ``method="exact"``; their ``delta="auto"`` is
    :func:`~torchrl_trgppo.kl2clip.composite_delta_from_epsilon`, per run with
    ``seed_dims``.

    Returns:
        ``(log_low, log_high)`` of :func:`composite_batch_shape`.
    """
    try:
        return _composite_bounds(
            dist, tensordict, delta, clip_epsilon, method, advantage, validate, delta_side,
            truncate, anneal_factor, seed_dims,
        )  # fmt: skip
    except ValueError as err:
        named = bad_composite_head(dist, tensordict) if validate and (
            "NaN or infinite" in str(err)) else None  # fmt: skip
        if named is None:
            raise
        raise ValueError(named) from err


def _composite_bounds(
    dist, tensordict, delta, clip_epsilon, method, advantage, validate, delta_side, truncate,
    anneal_factor, seed_dims,
):  # fmt: skip
    batch_shape = composite_batch_shape(dist, advantage)
    others = []
    z, log_prob = composite_heads(dist, tensordict, batch_shape, validate, others)
    dtype = _heads_dtype(dist)
    d, m = z.shape[-1], log_prob.shape[-1]
    if others:
        if method != "exact":
            raise ValueError(
                f"method={method!r} has no joint bounds for a composite policy with Beta, "
                f"Dirichlet, Gamma, TruncatedNormal or multi-binary heads; use "
                f"method='exact'."
            )
        return segment_trgppo_log_bounds(
            others, batch_shape, dtype, delta, clip_epsilon, advantage, validate,
            z=z, log_prob=log_prob, truncate=truncate, anneal_factor=anneal_factor,
            seed_dims=seed_dims,
        )  # fmt: skip
    if m == 0:  # one diagonal Gaussian of every head's coordinates
        shape_of = z.new_zeros(batch_shape, dtype=dtype)  # the bounds' shape and dtype
        return _gaussian_bounds(
            z, shape_of, delta, clip_epsilon, method, delta_side, validate, truncate,
            anneal_factor,
        )  # fmt: skip
    auto = isinstance(delta, str)
    if auto and validate and advantage is not None:
        check_advantage(advantage)
    if auto and advantage is None:
        raise KeyError(
            "delta='auto' for a composite policy with categorical heads uses the "
            "per-batch rule, which needs the advantage: run the value estimator (GAE) "
            "first, or set a numeric delta."
        )
    if d == 0 and m == 1:  # one categorical head: that head's bound, in its dtype
        log_prob = log_prob.to(dtype)
        if auto:
            rule = functools.partial(discrete_delta_from_epsilon, validate=False)
            delta = _per_run(rule, log_prob, advantage, clip_epsilon, seed_dims)
        log_low, log_high = discrete_log_bounds(log_prob[..., 0], delta, validate=validate)
        return _finish(log_low, log_high, clip_epsilon, truncate, anneal_factor)
    if method != "exact":
        raise ValueError(
            f"method={method!r} has no joint bounds for a composite policy with "
            f"categorical heads; use method='exact'."
        )
    return _composite_exact(
        z, log_prob, dtype, delta, clip_epsilon, advantage, validate, truncate, anneal_factor,
        seed_dims, advantage_checked=True,
    )  # fmt: skip


def _per_run(rule, log_prob, advantage, clip_epsilon, seed_dims, heads=False):
    # a per-batch epsilon rule over each run's own samples (the leading seed_dims);
    # log_prob [*B, M] with heads, [*B, 1] (one head) without
    if not heads:
        log_prob = log_prob[..., 0]
    if not seed_dims:
        return rule(log_prob, advantage, clip_epsilon)
    batch = log_prob.shape[: log_prob.ndim - heads]
    runs = batch[:seed_dims]
    tail = log_prob.shape[len(batch) :]
    per_run = rule(
        log_prob.reshape(*runs, -1, *tail), advantage.reshape(*runs, -1), clip_epsilon,
        dim=-1,
    )  # fmt: skip
    return per_run.reshape(*runs, *([1] * (len(batch) - seed_dims)))


# --------------------------------------------------------------------------------------
# The entry point: one call per batch
# --------------------------------------------------------------------------------------

#: the names of :func:`bound_statistics`' outputs, in the order it gives them
STATISTICS = (
    "clip_upper_mean",
    "clip_upper_max",
    "clip_lower_mean",
    "clip_lower_min",
    "clip_wider_fraction",
    "kl_mean",
    "kl_max",
)


class BoundsSource:
    """The TRGPPO bounds of an actor's stored samples: the one entry point of this layer.

    Built once (per loss or ``KLToClip``); called once per batch. It owns every decision
    between the data and the math: read the bounds already in the data (checked, and
    truncated again) or compute them; read a Gaussian's stored ``loc``/``scale``
    directly (eager) or rebuild the old distribution (compiled, or any other class);
    resolve ``delta="auto"``; whiten; truncate and anneal per the settings.

    Args:
        actor: the policy (a tensordict.nn probabilistic module or sequence); only its
            distribution class and keys are read.
        settings: the :class:`BoundsSettings`.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.modules import ProbabilisticActor, TanhNormal
        >>> from torchrl_trgppo import KLToClip
        >>> net = TensorDictModule(
        ...     torch.nn.Sequential(torch.nn.Linear(3, 4), NormalParamExtractor()),
        ...     ["observation"], ["loc", "scale"])
        >>> actor = ProbabilisticActor(net, ["loc", "scale"], distribution_class=TanhNormal,
        ...                            return_log_prob=True)
        >>> with torch.no_grad():
        ...     td = actor(TensorDict(observation=torch.randn(8, 3), batch_size=[8]))
        >>> source = BoundsSource(actor, BoundsSettings(delta=0.05))
        >>> keys = KLToClip(actor).tensor_keys  # action, sample_log_prob, log_low, log_high
        >>> bounds = source(td, keys, clip_epsilon=0.2)
        >>> bounds.log_high.shape, bool((bounds.log_high.exp() >= 1.2 - 1e-6).all())
        (torch.Size([8]), True)
    """

    statistic_names = STATISTICS  # what Bounds.statistics gives

    def __init__(self, actor, settings: BoundsSettings):
        self.prob_module = prob_module(actor)
        self.settings = settings
        # where the old Gaussian's loc/scale sit in the data (None: rebuild the
        # distribution), read once: per minibatch it is Python cost
        self.gaussian = stored_gaussian(self.prob_module)
        cls = self.prob_module.distribution_class
        name = getattr(cls, "__qualname__", None) or type(cls).__name__
        self.policy_code = float(zlib.crc32(name.encode()))
        _RECORDED_CLASSES[self.policy_code] = name
        self._record_cache: tuple | None = None

    def record(self, clip_epsilon, like: torch.Tensor) -> torch.Tensor:
        """The settings that make this source's bounds, as the float64 vector
        :data:`RECORD_FIELDS` names, on ``like``'s device: the policy's distribution class
        (the CRC-32 of its name), ``method`` and ``delta_side`` (their index), ``delta``
        (its value; -1 for ``"auto"``; ``-2 - sum`` for a tensor of several values),
        PPO's epsilon on each side (``clip_epsilon``, a number, a tensor or a pair), the
        anneal factor and the truncation. ``KLToClip`` writes it beside the bounds; a
        loss with ``stored_bounds="check"`` compares it with its own."""
        s = self.settings
        eps = clip_epsilon if isinstance(clip_epsilon, (tuple, list)) else (clip_epsilon,) * 2
        key = (s, like.device, *(e if not isinstance(e, torch.Tensor) else None for e in eps))
        if (
            self._record_cache is not None
            and self._record_cache[0] == key
            and not any(isinstance(e, torch.Tensor) for e in eps)
        ):
            return self._record_cache[1]
        if isinstance(s.delta, str):
            delta = -1.0
        elif isinstance(s.delta, torch.Tensor):
            d = s.delta.detach().to(device=like.device, dtype=torch.float64)
            delta = d.reshape(()) if d.numel() == 1 else -2.0 - d.sum()
        else:
            delta = float(s.delta)
        # epsilon in float32: ClipPPOLoss keeps it in a float32 buffer, KLToClip often
        # as the Python float it was given
        eps = [torch.as_tensor(e, device=like.device).detach().to(torch.float32) for e in eps]
        values = [
            self.policy_code, float(GAUSSIAN_METHODS.index(s.method)), delta,
            float(DELTA_SIDES.index(s.delta_side)), *eps, float(s.anneal_factor),
            float(s.truncate),
        ]  # fmt: skip
        out = torch.stack([
            torch.as_tensor(v, dtype=torch.float64, device=like.device).detach().reshape(())
            for v in values
        ])  # fmt: skip
        self._record_cache = (key, out)
        return out

    def __call__(
        self,
        tensordict: TensorDictBase,
        keys,
        clip_epsilon,
        *,
        advantage: torch.Tensor | Callable[[], torch.Tensor] | None = None,
        stored: bool = True,
        caller: str = "TRGClipPPOLoss",
    ) -> Bounds:
        """The :class:`Bounds` of ``tensordict``'s samples.

        Args:
            tensordict: the batch: the old policy's distribution parameters, the action
                and its log-probability (or the bounds themselves).
            keys: where they are: an object with the attributes ``action``,
                ``sample_log_prob``, ``log_low`` and ``log_high`` (a loss's or
                ``KLToClip``'s ``tensor_keys``).
            clip_epsilon: PPO's :math:`\\epsilon` (a number or a one-element tensor).
            advantage: the advantage, or a function that computes it, called only
                where the bounds need it (``delta="auto"`` on a categorical policy).
            stored: read the bounds at ``keys.log_low``/``log_high`` when the data holds
                them (``False``: always compute them, as ``KLToClip`` does).
            caller: the name the error messages give.
        """
        s = self.settings
        if s.validate and torch.compiler.is_compiling():
            # the checks read the batch on the host, which a graph cannot: say so before
            # torch.compile(fullgraph=True) fails on the first of them
            raise RuntimeError(
                f"{caller}(validate=True) checks every batch on the host, which "
                f"torch.compile(fullgraph=True) cannot trace: build it with validate=False "
                f"to compile it (and check the data eagerly, e.g. with KLToClip once per "
                f"batch)."
            )
        if s.validate and is_tensor_epsilon(clip_epsilon):
            # a schedule's tensor, annealed in place: its value checked where it is used
            check_clip_epsilon(clip_epsilon, read=True)
        self._check_batch(tensordict, caller)
        eps = host_epsilon(clip_epsilon)
        present = tensordict.keys(True)
        if stored and (keys.log_low in present or keys.log_high in present):
            log_low, log_high = self._read(tensordict, keys, eps, present, advantage)
            return Bounds(log_low, log_high, eps, s.seed_dims, self, tensordict)
        dist = None
        if self.gaussian is None:
            dist = old_distribution(self.prob_module, tensordict)
            if isinstance(dist, CompositeDistribution):
                return self._composite(dist, tensordict, eps, advantage)
        for name in ("action", "sample_log_prob"):
            key = getattr(keys, name)
            if key not in present:
                raise KeyError(
                    f"{caller} needs {name} at {key!r} to compute the clipping "
                    f"bounds; set it with {caller}.set_keys({name}=...)."
                )
        action, log_prob = tensordict.get(keys.action), tensordict.get(keys.sample_log_prob)
        # eager only: compiled, reading the distribution's parameters traces to a faster
        # graph (measured, benchmarks/bench_loss_overhead.py)
        params = None
        if self.gaussian is not None and not torch.compiler.is_compiling():
            params = stored_gaussian_params(self.prob_module, tensordict, self.gaussian)
        if params is not None:
            limits = self.gaussian.limits
            if limits is not None and isinstance(limits[0], torch.Tensor):
                limits = tuple(t.to(action.device) for t in limits)
            z = whiten(action, *params, self.gaussian.squash, limits, s.validate)
            log_low, log_high = _gaussian_bounds(
                z, log_prob, s.delta, eps, s.method, s.delta_side, s.validate,
                s.truncate, s.anneal_factor,
            )  # fmt: skip
            return Bounds(log_low, log_high, eps, s.seed_dims, self, tensordict, old_params=params)
        if dist is None:
            dist = old_distribution(self.prob_module, tensordict)
        if s.auto and needs_advantage(dist) and callable(advantage):
            advantage = advantage()
        log_low, log_high = trgppo_log_bounds(
            dist, action, log_prob, s.delta, eps, s.method, advantage, s.validate,
            delta_side=s.delta_side, truncate=s.truncate, anneal_factor=s.anneal_factor,
            seed_dims=s.seed_dims,
        )  # fmt: skip
        return Bounds(log_low, log_high, eps, s.seed_dims, self, tensordict, old_dist=dist)

    def _check_batch(self, tensordict, caller: str) -> None:
        # seed_dims leading dimensions are runs: at least one dimension of samples must
        # remain; a delta tensor may broadcast against the batch, not change its shape
        s = self.settings
        shape = tuple(tensordict.batch_size)
        if s.seed_dims and s.seed_dims >= len(shape):
            raise ValueError(
                f"{caller}(seed_dims={s.seed_dims}) treats the batch's first {s.seed_dims} "
                f"dimension(s) as runs, but the batch has shape {shape}: no dimension of "
                f"samples is left (seed_dims must be below the batch's {len(shape)})."
            )
        delta = s.delta
        if isinstance(delta, torch.Tensor) and delta.ndim:
            try:
                fits = torch.broadcast_shapes(delta.shape, shape) == torch.Size(shape)
            except RuntimeError:
                fits = False
            if not fits:
                raise ValueError(
                    f"{caller}'s delta tensor of shape {tuple(delta.shape)} does not "
                    f"broadcast to the batch's shape {shape} without changing it: give one "
                    f"delta, one per run (seed_dims) or one per sample."
                )

    def _composite(self, dist, tensordict, eps, advantage) -> Bounds:
        # the bounds' shape is the advantage's: compute it where it is not in the data
        s = self.settings
        if callable(advantage):
            advantage = advantage()
        log_low, log_high = composite_trgppo_log_bounds(
            dist, tensordict, s.delta, eps, s.method, advantage, s.validate,
            delta_side=s.delta_side, truncate=s.truncate, anneal_factor=s.anneal_factor,
            seed_dims=s.seed_dims,
        )  # fmt: skip
        return Bounds(log_low, log_high, eps, s.seed_dims, self, tensordict, old_dist=dist)

    def _read(self, tensordict, keys, eps, present, advantage=None):
        low_key, high_key = keys.log_low, keys.log_high
        if low_key not in present or high_key not in present:
            raise KeyError(
                f"the tensordict holds only one of the TRGPPO bounds {low_key!r} and "
                f"{high_key!r}; KLToClip writes both (or remove both to have the loss "
                f"compute them)."
            )
        log_low, log_high = tensordict.get(low_key), tensordict.get(high_key)
        batch_shape = self._batch_shape(tensordict, keys, present, advantage)
        if log_low.shape != batch_shape or log_high.shape != batch_shape:
            raise ValueError(
                f"the TRGPPO bounds at {low_key!r}/{high_key!r} have shapes "
                f"{tuple(log_low.shape)}/{tuple(log_high.shape)}, but the log-prob has shape "
                f"{tuple(batch_shape)}; they must match (one bound per sample)."
            )
        record = None
        if self.settings.stored_bounds == "check":
            record = self._stored_record(tensordict, keys, present, batch_shape)
        if self.settings.validate and log_low.device.type != "meta":
            self._check_stored(tensordict, keys, present, log_low, log_high, record, eps)
        log_low, log_high = log_low.detach(), log_high.detach()
        if not self.settings.truncate or (record is not None and self.settings.validate):
            # (a checked record: KLToClip truncated them with this epsilon already)
            return log_low, log_high
        # idempotent for bounds KLToClip truncated with the same epsilon
        return truncate_log_bounds(log_low, log_high, eps)

    def _stored_record(self, tensordict, keys, present, batch_shape):
        key = getattr(keys, "bounds_record", None)
        if key is None or key not in present:
            raise ValueError(
                f"the TRGPPO bounds at {keys.log_low!r}/{keys.log_high!r} carry no record "
                f"of the settings that made them (KLToClip writes one at {key!r}), so this "
                f"loss cannot tell whether its own settings made them: compute them with "
                f"KLToClip, remove them to have the loss compute its own, or build the loss "
                f"with stored_bounds='use' to take them as they are."
            )
        record = tensordict.get(key)
        if record.shape != (*batch_shape, len(RECORD_FIELDS)):
            raise ValueError(
                f"the bounds record at {key!r} has shape {tuple(record.shape)}, not "
                f"{(*batch_shape, len(RECORD_FIELDS))} (one record of {len(RECORD_FIELDS)} "
                f"settings per sample, as KLToClip writes it)."
            )
        return record

    def _record_mismatch(self, stored: torch.Tensor, own: torch.Tensor, key) -> ValueError:
        stored, own = stored.tolist(), own.tolist()

        def show(field, value):
            if field == "policy":
                return _RECORDED_CLASSES.get(value, f"a class of CRC-32 {int(value)}")
            if field == "method":
                return repr(GAUSSIAN_METHODS[int(value)])
            if field == "delta_side":
                return repr(DELTA_SIDES[int(value)])
            if field == "truncate":
                return str(bool(value))
            if field == "delta" and value == -1.0:
                return "'auto'"
            if field == "delta" and value <= -2.0:
                return f"a tensor of sum {-2.0 - value:g}"
            return f"{value:g}"

        diffs = [
            f"{field}: {show(field, a)} stored, {show(field, b)} here"
            for field, a, b in zip(RECORD_FIELDS, stored, own, strict=True)
            if a != b
        ]
        return ValueError(
            f"the TRGPPO bounds in the data were made with other settings than this "
            f"loss's ({'; '.join(diffs)}; the record at {key!r}): build KLToClip with the "
            f"loss's settings (clip_epsilon=loss.clip_epsilon shares its schedule), remove "
            f"the bounds to have the loss compute its own, or build the loss with "
            f"stored_bounds='use' to take them as they are."
        )

    def _check_stored(
        self, tensordict, keys, present, log_low, log_high, record=None, eps=None
    ) -> None:
        # one host read: the bounds finite and on their sides of 0 (l <= 1 <= u), made
        # with these settings (the record), and the stored log-prob the loss's ratio is
        # taken against finite too
        low_key, high_key = keys.log_low, keys.log_high
        ok = torch.isfinite(log_low + log_high) & (log_low <= 0) & (log_high >= 0)
        own = None
        if record is not None:
            own = self.record(eps, record)
            same = (record == own).all(-1)
            ok = ok & same
        key = keys.sample_log_prob
        log_prob = None
        if not isinstance(key, list) and key in present:
            log_prob = tensordict.get(key)
        if isinstance(log_prob, torch.Tensor) and log_prob.shape == log_low.shape:
            ok = ok & torch.isfinite(log_prob)
        if bool(ok.all()):
            return
        if own is not None and not bool(same.all()):
            first = record.reshape(-1, record.shape[-1])[int((~same).reshape(-1).nonzero()[0])]
            raise self._record_mismatch(first, own, keys.bounds_record)
        if not bool(torch.isfinite(log_low + log_high).all()):
            raise ValueError(
                f"the TRGPPO bounds at {low_key!r}/{high_key!r} hold NaN: whatever wrote "
                f"them (KLToClip with validate=False?) was given a broken batch."
            )
        if not bool(((log_low <= 0) & (log_high >= 0)).all()):
            raise ValueError(
                f"the TRGPPO bounds at {low_key!r}/{high_key!r} are out of order: every "
                f"sample needs log_low <= 0 <= log_high (l <= 1 <= u); they are not the "
                f"bounds KLToClip writes."
            )
        raise ValueError(
            f"log_prob (the stored sample log-probability at {key!r}) holds NaN or inf."
        )

    def _batch_shape(self, tensordict, keys, present, advantage) -> torch.Size:
        # one bound per log-prob; a composite policy's per-head log-probs (a list of
        # keys) give the shape the advantage has, or the heads' common one
        key = keys.sample_log_prob
        if not isinstance(key, list) and key in present:
            log_prob = tensordict.get(key)
            if isinstance(log_prob, torch.Tensor):
                return log_prob.shape
        if isinstance(advantage, torch.Tensor):
            return advantage.shape[:-1]
        dist = old_distribution(self.prob_module, tensordict)
        if isinstance(dist, CompositeDistribution):
            return composite_batch_shape(dist)
        return _event_batch_shape(dist)


@dataclass
class Bounds:
    """The per-sample log clipping range of a batch, as :class:`BoundsSource` gives it.

    ``log_low``/``log_high`` have the log-prob's batch shape. :meth:`statistics` reads
    the old policy the bounds were computed from, or, for bounds read from the data,
    looks it up there (only when asked).
    """

    log_low: torch.Tensor
    log_high: torch.Tensor
    clip_epsilon: float | torch.Tensor
    seed_dims: int
    source: BoundsSource = field(repr=False)
    tensordict: TensorDictBase = field(repr=False)
    old_params: tuple | None = field(default=None, repr=False)
    old_dist: D.Distribution | None = field(default=None, repr=False)

    def kl(self, new_dist: D.Distribution, log_weight: torch.Tensor | None = None):
        """Per state :math:`D_{KL}(\\pi_{old} \\| \\pi)`: exact where the old policy's
        parameters are in the data, else the per-sample estimate ``r - 1 - log r`` from
        ``log_weight`` (unbiased from samples of the old policy)."""
        params, dist = self.old_params, self.old_dist
        if params is None and dist is None:
            source = self.source
            if source.gaussian is not None and not torch.compiler.is_compiling():
                params = stored_gaussian_params(
                    source.prob_module, self.tensordict, source.gaussian
                )
            if params is None:
                try:
                    dist = old_distribution(source.prob_module, self.tensordict)
                except KeyError:
                    dist = None
        if params is not None:
            return diag_gaussian_kl(*params, new_dist)
        if dist is not None:
            return policy_kl(dist, new_dist, self.log_low.shape)
        if log_weight is None:
            raise KeyError(
                "the KL statistics need the old policy's distribution parameters in the "
                "data, or the log-ratio for the per-sample estimate."
            )
        return torch.expm1(log_weight) - log_weight

    def statistics(self, new_dist: D.Distribution, log_weight: torch.Tensor | None = None) -> dict:
        """:func:`bound_statistics` of these bounds against the updated policy ``new_dist``."""
        with torch.no_grad():
            kl = self.kl(new_dist, log_weight)
            return bound_statistics(
                self.log_low, self.log_high, kl, self.clip_epsilon, self.seed_dims
            )


# --------------------------------------------------------------------------------------
# The policy change and the statistics
# --------------------------------------------------------------------------------------


def policy_kl(
    old: D.Distribution, new: D.Distribution, batch_shape: torch.Size | None = None
) -> torch.Tensor:
    """Per-state KL, the paper's :math:`D^s_{KL}(\\pi_{old}, \\pi)` (Section 4.1).

    Exact for categorical policies and for diagonal Gaussians, tanh-squashed or not (the
    squash is a bijection and leaves the divergence unchanged), and for composite
    policies of those heads: the sum of the heads' divergences (independent given the
    state), each summed beyond ``batch_shape`` (default: the heads' common shape,
    :func:`composite_batch_shape`).

    Returns:
        A tensor of the policies' batch shape (``batch_shape`` for a composite).
    """
    if isinstance(old, CompositeDistribution):
        if batch_shape is None:
            batch_shape = composite_batch_shape(old)
        total = 0
        for name, head in old.dists.items():
            kl = policy_kl(head, new.dists[name])
            total = total + kl.reshape(*batch_shape, -1).sum(-1)
        return total
    if isinstance(unwrap(old), TruncatedNormalBase):
        return _truncated_normal_policy_kl(old, new)
    if is_discrete(old) or is_segment_family(old) or is_multi_binary(old):
        return D.kl_divergence(old, new)
    loc0, scale0, _ = gaussian_parts(old)
    return diag_gaussian_kl(loc0, scale0, new)


def _truncated_normal_policy_kl(old: D.Distribution, new: D.Distribution) -> torch.Tensor:
    # torch registers no KL for TorchRL's TruncatedNormal: the family's own, summed over
    # the coordinates its Independent wrappers reinterpret
    event_dims, dist = 0, old
    while isinstance(dist, D.Independent):
        event_dims += dist.reinterpreted_batch_ndims
        dist = dist.base_dist
    b0, b1 = unwrap(old), unwrap(new)
    parts = (b0.loc, b0.scale, b1.loc, b1.scale, b0._non_std_a, b0._non_std_b)
    kl = truncated_normal_kl(*(p.to(torch.float64) for p in parts)).to(b0.loc.dtype)
    return kl.sum(tuple(range(-event_dims, 0))) if event_dims else kl


def diag_gaussian_kl(loc0, scale0, new: D.Distribution) -> torch.Tensor:
    """``KL(N(loc0, scale0^2) || new)`` of diagonal Gaussians, summed over the last dim."""
    loc1, scale1, _ = gaussian_parts(new)
    var_ratio = (scale0 / scale1).square()
    shift = (loc1 - loc0) / scale1
    per_dim = torch.addcmul(var_ratio, shift, shift) - var_ratio.log()
    return (per_dim.sum(-1) - loc0.shape[-1]) * 0.5


def bound_statistics(log_low, log_high, kl, clip_epsilon, seed_dims: int = 0) -> dict:
    """The clipping-range and KL statistics of a batch, one number each (per run).

    ``clip_upper_mean``/``clip_upper_max`` of :math:`u^{\\delta,\\epsilon}`,
    ``clip_lower_mean``/``clip_lower_min`` of :math:`l^{\\delta,\\epsilon}`,
    ``clip_wider_fraction`` (the share of samples whose range is wider than PPO's on
    either side, PPO's range rounded as the truncation rounds it in the bounds' dtype, so a
    truncated sample never counts), and ``kl_mean``/``kl_max`` over states. Over the whole
    batch whatever its dimensions; with ``seed_dims`` per run (the leading dimensions).
    """
    lead = log_low.shape[:seed_dims]
    log_low, log_high, kl = (t.reshape(*lead, -1) for t in (log_low, log_high, kl))
    # stacked: at 64 samples each reduction is dispatch cost, not arithmetic
    dtype = log_high.dtype
    ratio_means = torch.stack([log_high, log_low]).exp().mean(-1)
    maxes = torch.stack([log_high, log_low.neg(), kl.to(dtype)]).amax(-1)
    extremes = maxes[:2].exp()
    lower, upper = log_epsilon_sides(clip_epsilon, dtype)
    wider = (log_high > upper) | (log_low < lower)
    return {
        "clip_upper_mean": ratio_means[0],
        "clip_upper_max": extremes[0],
        "clip_lower_mean": ratio_means[1],
        "clip_lower_min": extremes[1].reciprocal(),
        "clip_wider_fraction": wider.to(dtype).mean(-1),
        "kl_mean": kl.mean(-1).to(dtype),
        "kl_max": maxes[2],
    }
