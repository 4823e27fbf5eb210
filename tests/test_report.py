"""The reproduction report on real (tiny) runs, and its statistics."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from torchrl_trgppo.experiments import report
from torchrl_trgppo.experiments.cli import register_configs
from torchrl_trgppo.experiments.config import CONFIG_DIR
from torchrl_trgppo.experiments.trainer import Trainer

register_configs()  # configs/' schema in Hydra's ConfigStore, as the app has it


def test_avg_return_last40_and_threshold():
    m = {
        "frames": np.array([100.0, 200.0, 300.0]),
        "episodes": np.array([2.0, 2.0, 1.0]),
        "episode_return": np.array([0.0, 10.0, 20.0]),
        "return_mean100": np.array([0.0, 5.0, 8.0]),
    }
    # 5 episodes: the last 40% are the last 2 (20 and one of the 10s)
    assert report.avg_return_last(m, 0.4) == pytest.approx(15.0)
    assert report.timesteps_to_threshold(m, 5.0) == 200
    assert report.timesteps_to_threshold(m, 9.0) is None


def test_iqm_matches_the_definition():
    # skewed, unsorted: the IQM (mean of the middle half) is neither the mean nor the median
    x = np.array([900.0, 1.0, 3.0, 2.0, 5.0, 4.0, 8.0, 13.0])
    iqm, lo, hi = report.iqm_with_ci(x)
    assert iqm == pytest.approx(np.mean([3.0, 4.0, 5.0, 8.0]))
    assert iqm != pytest.approx(np.mean(x)) and iqm != pytest.approx(np.median(x))
    assert lo <= iqm <= hi


def test_report_on_real_runs(tmp_path):
    for algo in ("ppo", "trgppo"):
        for seed in (0, 1):
            with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
                cfg = compose(
                    "config",
                    overrides=["env=hopper", f"algo={algo}", f"seed={seed}", "total_frames=512",
                               "ppo.frames_per_batch=256", "ppo.epochs=1", "progress=false",
                               "compile=false"],
                )  # fmt: skip
            Trainer(cfg, tmp_path / "runs" / f"{algo}{seed}").run(progress=False)
    out = tmp_path / "out"
    out.mkdir()
    (out / "NOTES.md").write_text("## Observations\n\nold\n\n## Conclusion\n\nact on this\n")
    runs = report.report(tmp_path / "runs", out, copy_metrics=True)
    assert len(runs) == 4
    # the hand-written conclusion goes before the tables, the other notes after the figures
    readme = (out / "README.md").read_text()
    assert readme.index("## Conclusion") < readme.index("## Ours") < readme.index("## Figures")
    assert readme.index("## Figures") < readme.index("## Observations")
    assert readme.count("act on this") == 1
    with open(out / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["algo"] for r in rows} == {"ppo", "trgppo"}
    assert {"env", "algo", "seed", "frames", "avg_return_last40", "timesteps_to_threshold"} <= set(
        rows[0]
    )
    assert (out / "hopper" / "trgppo" / "seed1" / "metrics.csv").is_file()
    table = (out / "table.md").read_text()
    assert "| hopper | trgppo | 2 |" in table and "3200.5" in table
    # the stability table: PPO's maximal KL is the unit, its clipping range PPO's 1.2
    stable = table[table.index("Stability and exploration") :]
    ppo_row = next(line for line in stable.splitlines() if "| hopper | ppo | 2 |" in line)
    assert ppo_row.split("|")[6].strip() == "1.00"
    assert ppo_row.split("|")[7].strip().startswith("1.20 ±")
    kl = [report._run_mean(r, "kl_max") for r in runs if r["algo"] == "trgppo"]
    assert f"{np.mean(kl):.3f} ± {np.std(kl):.3f}" in stable
    entropy = [report.last_share_mean(r["metrics"]["entropy"]) for r in runs if r["algo"] == "ppo"]
    assert ppo_row.split("|")[9].strip() == f"{np.mean(entropy):.2f} ± {np.std(entropy):.2f}"
    for stem in ("returns", "entropy", "clip_upper_mean", "kl_max"):
        assert (out / f"{stem}_modern.png").stat().st_size > 1000
        assert f"({stem}_modern.png)" in readme
    # rliable's statistics: per task and algorithm, P(improvement) per task, over tasks
    stats = json.loads((out / "statistics.json").read_text())["modern"]
    for algo in ("ppo", "trgppo"):
        point, low, high = stats["tasks"]["hopper"][algo]["iqm"]
        assert low <= point <= high and stats["tasks"]["hopper"][algo]["runs"] == 2
    p, low, high = stats["probability_of_improvement"]["hopper"]["trgppo > ppo"]
    assert 0 <= low <= p <= high <= 1
    assert stats["aggregate"]["ppo"]["normalised_mean"][0] == pytest.approx(1.0)
    assert math.isfinite(stats["normalisation"]["hopper"]["random"])
    assert (out / "performance_profile_modern.png").stat().st_size > 1000
    assert (out / "probability_of_improvement_modern.png").stat().st_size > 1000
    assert "P(run > a PPO run)" in (out / "README.md").read_text()
    # the copied tree reports the same numbers without the run directories
    again = report.find_runs(out)
    assert sorted(r["avg_return_last40"] for r in again) == sorted(
        r["avg_return_last40"] for r in runs
    )


def test_paper_style_metrics_on_known_curves():
    """Seed-averaged curve: first iteration at the threshold, mean of the last 40%."""
    frames = np.arange(1, 11) * 1000
    a = np.array([0, 1, 2, 3, 4, 5, 6, 7, 8, 9], dtype=float)
    b = np.array([0, 1, 2, 5, 6, 5, 6, 7, 8, 11], dtype=float)
    c = np.array([0, 1, 2, 1, 2, 5, 6, 7, 8, 10, 99], dtype=float)  # longer: cut
    # mean curve: 0 1 2 3 4 5 6 7 8 10; reaches 4 first at iteration 5 (frames 5000)
    out = report.paper_style_metrics([a, b, c], frames, threshold=4.0)
    assert out == {"timesteps_to_threshold": 5000, "avg_return_last40": 7.75, "seeds": 3}
    # no seed reaching it alone is not the question: the MEAN curve must reach it
    assert report.paper_style_metrics([a, b], frames, 100.0)["timesteps_to_threshold"] is None
    # a NaN iteration (no evaluation) is skipped, not zero
    nan = a.copy()
    nan[-1] = np.nan
    assert report.paper_style_metrics([nan], frames)["avg_return_last40"] == pytest.approx(7.0)


def test_report_reads_protocols_apart(tmp_path):
    for protocol in ("modern", "paper"):
        with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
            cfg = compose(
                "config",
                overrides=["env=hopper", "algo=ppo", f"protocol={protocol}", "total_frames=512",
                           "ppo.frames_per_batch=256", "ppo.epochs=1", "progress=false",
                           "compile=false"],
            )  # fmt: skip
        Trainer(cfg, tmp_path / "runs" / protocol).run(progress=False)
    out = tmp_path / "out"
    runs = report.report(tmp_path / "runs", out, copy_metrics=True)
    assert sorted(r["protocol"] for r in runs) == ["modern", "paper"]
    assert (out / "paper" / "hopper" / "ppo" / "seed0" / "metrics.csv").is_file()
    assert (out / "hopper" / "ppo" / "seed0" / "metrics.csv").is_file()
    assert sorted(r["protocol"] for r in report.find_runs(out)) == ["modern", "paper"]
    table = (out / "table.md").read_text()
    assert "| paper | hopper | ppo | 1 |" in table and "Paper-style" in table
    with open(out / "summary.csv") as f:
        assert {r["protocol"] for r in csv.DictReader(f)} == {"modern", "paper"}
    # the report's console ending, in words: the runs by protocol, task and algorithm
    lines = report.report_lines(runs, out, 1.5)
    assert lines[0] == "report: 2 runs read in 1.5 s"
    assert any(l.split() == ["modern", "hopper", "ppo", "(1", "seed)"] for l in lines)
    assert any(l.split() == ["paper", "hopper", "ppo", "(1", "seed)"] for l in lines)
    assert str(out) in lines[-1] and "|" not in "".join(lines)


def test_a_cells_intervals_depend_on_its_own_runs_only():
    """Adding a task (or an algorithm) to the report leaves every other cell's bootstrap
    intervals as they were: each cell draws from a stream of its own."""
    from torchrl_trgppo.experiments.statistics import rliable_statistics

    rng = np.random.default_rng(0)

    def cell(env, algo, mean):
        return [{"protocol": "paper", "env": env, "algo": algo, "seed": k,
                 "avg_return_last40": float(mean + 100 * rng.standard_normal())}
                for k in range(10)]  # fmt: skip

    hopper = cell("hopper", "ppo", 2000) + cell("hopper", "trgppo_paper", 2100)
    cheetah = cell("halfcheetah", "ppo", 3000) + cell("halfcheetah", "trgppo_paper", 3900)
    ids = {}  # no random-policy returns needed: the aggregate is left out
    alone = rliable_statistics(hopper, ids, reps=500)["paper"]
    both = rliable_statistics(cheetah + hopper, ids, reps=500)["paper"]
    assert alone["tasks"]["hopper"] == both["tasks"]["hopper"]
    assert (
        alone["probability_of_improvement"]["hopper"]
        == both["probability_of_improvement"]["hopper"]
    )
    # and the table's interval is the statistics file's, whatever order the runs come in
    ppo = [r["avg_return_last40"] for r in hopper if r["algo"] == "ppo"]
    table = report.iqm_with_ci(ppo[::-1], reps=500, cell=("paper", "hopper", "ppo"))
    assert list(table) == alone["tasks"]["hopper"]["ppo"]["iqm"]


def test_aggregate_covers_the_tasks_each_algorithm_ran():
    """A task PPO ran but a challenger has not yet (an unfinished cell) drops out of that
    challenger's aggregate and its probability of improvement, not the challenger: both
    are over the tasks it ran, and say which."""
    from torchrl_trgppo.experiments.statistics import rliable_statistics

    rng = np.random.default_rng(1)

    def cell(env, algo, mean):
        return [{"protocol": "paper", "env": env, "algo": algo, "seed": k,
                 "avg_return_last40": float(mean + 50 * rng.standard_normal())}
                for k in range(6)]  # fmt: skip

    runs = (cell("hopper", "ppo", 2000) + cell("hopper", "trgppo_paper", 2400)
            + cell("walker2d", "ppo", 1700) + cell("walker2d", "trgppo_paper", 2100)
            + cell("swimmer", "ppo", 100))  # fmt: skip
    ids = {"hopper": "Hopper-v5", "walker2d": "Walker2d-v5", "swimmer": "Swimmer-v5"}
    agg = rliable_statistics(runs, ids, reps=300)["paper"]["aggregate"]
    assert agg["ppo"]["tasks"] == ["hopper", "swimmer", "walker2d"]
    assert agg["trgppo_paper"]["tasks"] == ["hopper", "walker2d"]
    name = "trgppo_paper > ppo"
    assert agg["probability_of_improvement_tasks"][name] == ["hopper", "walker2d"]
    p, low, high = agg["probability_of_improvement"][name]
    assert 0.5 < low <= p <= high <= 1  # 400 ahead on both tasks, spread 50


def test_the_exact_bounds_are_compared_with_the_released_ones():
    """``trgppo > trgppo_paper`` per task and over the tasks both ran, in
    ``statistics.json`` and in its table: where the exact bounds differ from the
    authors' approximation."""
    from torchrl_trgppo.experiments.statistics import rliable_statistics

    rng = np.random.default_rng(2)

    def cell(env, algo, mean, n=6):
        return [{"protocol": "paper", "env": env, "algo": algo, "seed": k,
                 "avg_return_last40": float(mean + 50 * rng.standard_normal())}
                for k in range(n)]  # fmt: skip

    runs = (cell("hopper", "ppo", 2000) + cell("hopper", "trgppo_paper", 2000)
            + cell("hopper", "trgppo", 1500) + cell("swimmer", "ppo", 100)
            + cell("swimmer", "trgppo_paper", 100, 5) + cell("swimmer", "trgppo", 100))  # fmt: skip
    ids = {"hopper": "Hopper-v5", "swimmer": "Swimmer-v5"}
    stats = rliable_statistics(runs, ids, reps=300)
    s = stats["paper"]
    name = "trgppo > trgppo_paper"
    p, low, high = s["probability_of_improvement"]["hopper"][name]
    assert 0 <= low <= p <= high < 0.5  # 500 behind, spread 50
    assert name in s["probability_of_improvement"]["swimmer"]
    assert s["aggregate"]["probability_of_improvement_tasks"][name] == ["hopper", "swimmer"]
    # the pairs against PPO keep their own bootstrap streams
    alone = rliable_statistics([r for r in runs if r["algo"] != "trgppo_paper"], ids, reps=300)
    against_ppo = "trgppo > ppo"
    assert (
        alone["paper"]["probability_of_improvement"]["hopper"][against_ppo]
        == s["probability_of_improvement"]["hopper"][against_ppo]
    )
    table = report.statistics_table(stats)
    assert "| paper | hopper | 6 / 6 |" in table and "| paper | swimmer | 6 / 5 |" in table
    assert "| paper | all (hopper, swimmer), PPO-normalised | |" in table


def test_the_performance_profile_is_the_same_on_every_regeneration(tmp_path):
    """rliable's bootstrap reads numpy's global generator: seeded, the committed figure
    does not change when the report is run again on the same runs."""
    from torchrl_trgppo.experiments.statistics import plot_statistics

    rng = np.random.default_rng(3)
    stats = {"paper": {"_matrices": {"ppo": rng.normal(1, 0.2, (6, 2)),
                                     "trgppo": rng.normal(1.1, 0.2, (6, 2))},
                       "probability_of_improvement": {}, "aggregate": {}}}  # fmt: skip
    first = [p.read_bytes() for p in plot_statistics(stats, tmp_path)]
    np.random.seed(123)  # noqa: NPY002 (whatever state the caller left)
    again = [p.read_bytes() for p in plot_statistics(stats, tmp_path)]
    assert first and first == again


def test_the_aggregate_takes_the_first_seeds_of_a_task_with_more():
    """Over tasks every algorithm contributes as many runs per task as its smallest cell:
    on a task with more, the runs of the lowest seeds, not its lowest scores (with the
    lowest scores, PPO's own normalised mean fell below the 1 it is defined to be)."""
    from torchrl_trgppo.experiments.statistics import rliable_statistics

    def cell(env, algo, values):
        return [{"protocol": "paper", "env": env, "algo": algo, "seed": k,
                 "avg_return_last40": float(v)} for k, v in enumerate(values)]  # fmt: skip

    # Hopper: 10 seeds around 2000, then 5 far lower; Swimmer: 10 seeds
    hopper = [2000 + 10 * k for k in range(10)] + [500] * 5
    runs = cell("hopper", "ppo", hopper) + cell("swimmer", "ppo", [100 + k for k in range(10)])
    ids = {"hopper": "Hopper-v5", "swimmer": "Swimmer-v5"}
    s = rliable_statistics(runs, ids, reps=200)["paper"]
    norm = s["normalisation"]["hopper"]
    first = (np.array(hopper[:10]) - norm["random"]) / (norm["ppo"] - norm["random"])
    expected = (first.mean() + 1.0) / 2  # Swimmer's ten runs average to exactly 1
    assert s["aggregate"]["ppo"]["normalised_mean"][0] == pytest.approx(expected)


def test_the_report_names_the_machines_the_runs_recorded(tmp_path):
    """The README's machine line comes from the runs: each machine a run's summary.json
    (or a committed run's machine.txt) names, with its count; runs without one say so."""
    run = tmp_path / "hopper" / "ppo" / "seed0"
    run.mkdir(parents=True)
    (run / "machine.txt").write_text("Some CPU, 2 cores\n")
    assert report._committed_machine(run) == "Some CPU, 2 cores"
    runs = [{"machine": "Some CPU, 2 cores"}] * 2 + [{"machine": None}]
    assert report.machines_line(runs) == (
        "Some CPU, 2 cores (2 runs); machines the runs did not record (1 runs)"
    )


def test_the_report_checks_what_it_reads(tmp_path, capsys):
    """A torn metrics.csv (cut mid-row), a file that is not text, an unreadable
    summary.json and a second copy of a run are each named and left out, with a count in
    the tables' note, while the good runs are reported; a metric all NaN is drawn as
    absent; a folder of diverged runs only says so."""
    src = Path(report.__file__).resolve().parents[2] / "results" / "mujoco" / "hopper" / "ppo"
    runs = tmp_path / "runs"
    for k in range(3):
        dest = runs / "hopper" / "ppo" / f"seed{k}"
        dest.mkdir(parents=True)
        text = (src / f"seed{k}" / "metrics.csv").read_text()
        if k == 2:  # kl_max never computed: all NaN
            lines = text.splitlines()
            col = lines[0].split(",").index("kl_max")
            rows = [line.split(",") for line in lines[1:]]
            for r in rows:
                r[col] = "nan"
            text = "\n".join([lines[0], *(",".join(r) for r in rows)]) + "\n"
        (dest / "metrics.csv").write_text(text)
    torn = runs / "hopper" / "ppo" / "seed3"
    torn.mkdir()
    good = (src / "seed3" / "metrics.csv").read_text()
    (torn / "metrics.csv").write_text(good[: len(good) // 2])  # cut mid-row
    binary = runs / "hopper" / "ppo" / "seed4"
    binary.mkdir()
    (binary / "metrics.csv").write_bytes(b"\xff\xfe\x00garbage")
    # two launched runs of one (protocol, env, algo, seed), and one whose summary.json is torn
    for name in ("a", "b"):
        d = runs / "launched" / name
        d.mkdir(parents=True)
        (d / "metrics.csv").write_text((src / "seed5" / "metrics.csv").read_text())
        (d / "summary.json").write_text(json.dumps(
            {"env": "hopper", "algo": "ppo", "seed": 5, "complete": True}))  # fmt: skip
    broken = runs / "launched" / "c"
    broken.mkdir()
    (broken / "metrics.csv").write_text((src / "seed6" / "metrics.csv").read_text())
    (broken / "summary.json").write_text('{"env": "hopper", "al')
    out = tmp_path / "out"
    found = report.report(runs, out)
    assert sorted(r["seed"] for r in found) == [0, 1, 2, 5]
    err = capsys.readouterr().err
    assert "seed3/metrics.csv: cut mid-row" in err
    assert "seed4/metrics.csv: not a text file" in err
    assert "launched/b/metrics.csv: the same run as" in err and "counted once" in err
    assert "launched/c/summary.json: unreadable summary.json" in err
    assert "Left out of these tables: 4 metrics.csv" in (out / "table.md").read_text()
    assert (out / "kl_max_modern.png").is_file()  # drawn from the seeds that have it
    # a folder whose runs all diverged says so
    diverged = tmp_path / "diverged" / "r"
    diverged.mkdir(parents=True)
    (diverged / "metrics.csv").write_text((src / "seed0" / "metrics.csv").read_text())
    record = {"env": "hopper", "algo": "ppo", "seed": 0, "complete": False, "status": "diverged"}
    (diverged / "summary.json").write_text(json.dumps(record))
    with pytest.raises(SystemExit, match="the 1 found all diverged"):
        report.report(tmp_path / "diverged", tmp_path / "out2")
