# protocol=modern (the default), 10 seeds per process (issue 14's repeat), and the paper
# text's isotropic reduction on Hopper (two processes of 5 seeds, a core each):
python examples/train.py -m protocol=modern env=hopper,walker2d,halfcheetah algo=ppo,trgppo \
    num_seeds=10 seed=0 progress=false hydra.sweep.dir=runs/sweep14
python examples/train.py -m hydra/launcher=cores protocol=modern env=hopper \
    algo=trgppo_isotropic num_seeds=5 seed=0,5 progress=false hydra.sweep.dir=runs/sweep14
# protocol=paper, 10 seeds per process (issue 14's sweep; one process per cell, a core each;
# a cell that stopped resumes with resume=true hydra.run.dir=<its seeds0-9 folder>):
python examples/train.py -m protocol=paper env=hopper,walker2d,halfcheetah,swimmer,reacher \
    algo=ppo,trgppo_paper,trgppo num_seeds=10 seed=0 progress=false hydra.sweep.dir=runs/sweep14
# raised to 15 seeds (seeds 10-14):
python examples/train.py -m protocol=paper env=hopper,walker2d,halfcheetah \
    algo=ppo,trgppo_paper num_seeds=5 seed=10 progress=false hydra.sweep.dir=runs/sweep14
# the paper's third column; then TorchRL's own beta rule, whose runs (named ppo_penalty in
# their summary.json) are committed under <env>/ppo_penalty_minibatch/:
python examples/train.py -m protocol=paper env=hopper,walker2d,halfcheetah,swimmer,reacher \
    algo=ppo_penalty num_seeds=10 seed=0 progress=false hydra.sweep.dir=runs/sweep14
python examples/train.py -m protocol=paper env=hopper,walker2d,halfcheetah,reacher \
    algo=ppo_penalty algo.beta_update=minibatch num_seeds=10 seed=0 progress=false \
    hydra.sweep.dir=runs/sweep14_beta_minibatch
python -m torchrl_trgppo.experiments.report runs/sweep14 results/mujoco --copy-metrics
# then, from the committed metrics.csv files alone (this file is read for this block):
python -m torchrl_trgppo.experiments.report results/mujoco results/mujoco
