"""`v4c perf env` at a tiny size: it runs, reports every row and formats its table (speed itself is
measured by the command, not asserted here)."""

from __future__ import annotations

from v4c_env.perf import env as perf_env


def test_perf_env_reports_every_row(monkeypatch):
    monkeypatch.setattr(perf_env, "NUM_SCENES", 1)
    result = perf_env.run(steps=40)
    for name in ("random", "constant_velocity", "constant_velocity_no_targets", "constant_velocity_new_scenes"):
        row = result[name]
        assert row["steps"] == 40 and row["resets"] >= 1
        assert row["steps_per_s"] > 0 and row["steps_per_s_with_resets"] <= row["steps_per_s"]
        assert row["steps_per_cpu_s_with_resets"] > 0
    assert result["memory_mb"]["steps"] == 40
    table = perf_env.format_table(result)
    assert "constant_velocity_no_targets" in table and "new_scenes" in table and "memory added" in table
