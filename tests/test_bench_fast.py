"""scripts/bench_fast.py: the ablation levers and the ablation table (pure parts, no training)."""
import dataclasses

import pytest

from drnerf.errors import UserError
from drnerf.field import make_config
from drnerf.train import TrainConfig
from script_module import load_script


def _bench():
    return load_script("bench_fast")


def test_every_lever_turns_off_a_default_of_the_fast_config():
    """Each LEVERS entry names TrainConfig / fast HashGridConfig entries whose override differs
    from the fast default (an ablation that changed nothing would be a silent no-op)."""
    bench = _bench()
    train, field = TrainConfig(field="fast"), make_config("fast")
    flat_field = {**dataclasses.asdict(field), **dataclasses.asdict(field.occupancy)}
    assert bench.LEVERS
    for name, lever in bench.LEVERS.items():
        assert lever["train"] or lever["field"], name
        for key, off in lever["train"].items():
            assert getattr(train, key) != off, (name, key)
            dataclasses.replace(train, **{key: off})          # a valid config
        for key, off in lever["field"].items():
            assert flat_field[key] != off, (name, key)


def test_field_overrides_reach_the_occupancy_settings():
    bench = _bench()
    base = make_config("fast")
    cfg = bench.field_config(base, {"late_start": 0, "log2_table_size": 16,
                                    "grid_update_every": 4})
    assert (cfg.occupancy.late_start, cfg.occupancy.update_every) == (0, 4)
    assert cfg.log2_table_size == 16 and base.occupancy.late_start == 512
    assert dataclasses.replace(cfg.occupancy, late_start=512, update_every=8) == base.occupancy


def test_ablations_expand_all_and_reject_unknown_names():
    bench = _bench()
    names = list(bench.LEVERS)
    assert bench.ablations(["all"]) == names
    assert bench.ablations([names[0], names[0]]) == [names[0]]
    with pytest.raises(UserError, match="choose from"):
        bench.ablations(["no_such_lever"])


def test_ablation_table_has_one_column_per_run():
    """Curves (time, step, PSNR): the full run at 60 s reads 28.5, at 300 s 31.25; the ablated
    run has no evaluation near 300 s (it stopped at 120 s) and reads '-' there."""
    bench = _bench()
    results = {"drnerf": {"curve": [(60.1, 900, 28.5), (300.2, 4800, 31.25)]},
               "drnerf-random_bg": {"curve": [(60.3, 910, 27.0), (120.0, 1800, 29.0)]},
               "peer": {"curve": [(60.0, 100, 21.0)]}}
    lines = bench.ablation_table(results).splitlines()
    assert lines[0].split() == ["PSNR", "full", "-", "random_bg"]
    assert lines[1].split() == ["@60s", "28.50", "27.00"]
    assert lines[2].split() == ["@300s", "31.25", "-"]


def test_supersampled_table_lists_the_runs_that_measured_it():
    """Only runs with a 'supersampled' curve get a row; '-' where no evaluation came near the
    time (psnr_at's rule); no run with one → an empty string."""
    bench = _bench()
    results = {"drnerf": {"curve": [(30.0, 400, 26.0)],
                          "supersampled": {"supersample": 2,
                                           "curve": [(30.0, 400, 26.4), (300.1, 4000, 31.9)]}},
               "peer": {"curve": [(30.0, 100, 20.0)]}}
    lines = bench.supersampled_table(results, times=(30, 120, 300)).splitlines()
    assert lines[0].split() == ["method", "(2x2", "rays", "per", "pixel)", "PSNR@30s",
                                "PSNR@120s", "PSNR@300s"]
    assert lines[1].split() == ["drnerf", "26.40", "-", "31.90"]
    assert len(lines) == 2
    assert bench.supersampled_table({"peer": results["peer"]}) == ""


def test_supersampled_curve_takes_the_times_of_the_main_curve():
    """The supersampled PSNRs get run_timed's times and steps, evaluation by evaluation, so
    psnr_at finds the one at 300 s (an evaluation at training time 300.1 s)."""
    bench = _bench()
    curve = [(30.02, 400, 26.0), (300.1, 4000, 30.9)]
    ss = bench.supersampled_curve(curve, [26.4, 31.9])
    assert ss == [(30.02, 400, 26.4), (300.1, 4000, 31.9)]
    assert bench.psnr_at(ss, 300) == 31.9
