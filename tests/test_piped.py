"""Output into a pipe, as ``uavq … | cat`` or a log sees it: rich tables are drawn as wide as their rows need,
so no row is ever split across lines (README: piped output is never wrapped)."""

import subprocess

from conftest import make_session, subprocess_env, train_here, uavq_argv


def piped(root, *args) -> list[str]:
    """``uavq ARGS`` with stdout a real pipe (COLUMNS unset, so rich would assume 80 columns)."""
    out = subprocess.run(uavq_argv(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=subprocess_env(root),
                         timeout=120, text=True)
    assert out.returncode == 0, out.stderr
    return out.stdout.splitlines()


def table_rows(lines: list[str]) -> list[str]:
    return [ln for ln in lines if ln.startswith("│")]


def test_reproduce_piped_keeps_each_row_on_one_line(root):
    lines = piped(root, "reproduce", "--seeds", "20", "--episodes", "10")
    rows = table_rows(lines)
    assert any("batteries to converge (110 moves each)" in ln for ln in rows), "\n".join(lines)
    assert len(rows) == 7 and all(ln.count("│") == 5 for ln in rows), "\n".join(lines)  # 7 quantities, 4 columns
    assert len({len(ln) for ln in lines if ln[:1] in "┏┃┡│└"}) == 1  # every line of the table one width


def test_show_q_of_a_room_with_levels_piped_is_not_squeezed_to_80_columns(root):
    make_session(root, "r", grid={"width": 4, "height": 4, "levels": 3, "start": [1, 1, 1], "goal": [4, 4, 3]})
    train_here(root, "r", episodes=2)
    lines = piped(root, "show-q", "r")
    rows = table_rows(lines)
    assert len(rows) == 4 * 4 * 3 - 1  # every free cell but the goal, one line each
    assert all(ln.count("│") == 9 for ln in rows)  # cell, six actions, greedy
    assert not any("…" in ln for ln in lines), "\n".join(lines[:6])
    assert max(len(ln) for ln in lines) > 80
