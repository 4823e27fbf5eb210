"""Every test process compiles into inductor's cache folder of its CPU capability (see
``inductor_cache_per_capability``): `.ci/run` runs the library's tests again under another
capability, whose kernels must not come from this one's cache."""

from torchrl_trgppo.experiments.step import inductor_cache_per_capability

inductor_cache_per_capability()
