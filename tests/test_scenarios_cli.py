"""Bounds of the scenarios CLI's flags (python -m marl_sa.scenarios); tests/test_airspace.py holds its output."""

from __future__ import annotations

import pytest

from marl_sa import scenarios


# Without the bound the CLI writes files until the disk is full: the timeout ends that as a failure.
@pytest.mark.timeout(30)
@pytest.mark.parametrize("episodes", ["1000000000", str(scenarios.MAX_EPISODES + 1)])
def test_too_many_episodes_is_refused_before_any_file(tmp_path, capsys, episodes):
    out = tmp_path / "out"
    assert scenarios.main(["--case", "a", "--episodes", episodes, "--out", str(out)]) == scenarios.EXIT_USAGE
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert "--episodes" in err and str(scenarios.MAX_EPISODES) in err, err
    assert not out.exists()


def test_the_bound_is_in_help(capsys):
    with pytest.raises(SystemExit) as exit_info:
        scenarios.main(["--help"])
    assert exit_info.value.code == 0
    assert f"N <= {scenarios.MAX_EPISODES}" in " ".join(capsys.readouterr().out.split())
