"""``nlosjax.progress``: bars when interactive, silent in logs."""

from __future__ import annotations

import io

import pytest

from nlosjax import progress as P


class FakeTTY(io.StringIO):
    def isatty(self):
        return True


@pytest.fixture(autouse=True)
def _reset(monkeypatch):
    monkeypatch.delenv("NLOSJAX_PROGRESS", raising=False)
    P.set_enabled(None)
    yield
    P.set_enabled(None)


def test_enabled_follows_argument_override_environment_terminal(monkeypatch):
    assert P.progress_enabled(stream=FakeTTY()) is True
    assert P.progress_enabled(stream=io.StringIO()) is False  # a log file
    monkeypatch.setenv("NLOSJAX_PROGRESS", "0")
    assert P.progress_enabled(stream=FakeTTY()) is False
    monkeypatch.setenv("NLOSJAX_PROGRESS", "on")
    assert P.progress_enabled(stream=io.StringIO()) is True
    P.set_enabled(False)
    assert P.progress_enabled(stream=FakeTTY()) is False
    assert P.progress_enabled(True) is True  # the call's own choice wins
    monkeypatch.setenv("NLOSJAX_PROGRESS", "maybe")
    P.set_enabled(None)
    with pytest.raises(ValueError, match="NLOSJAX_PROGRESS"):
        P.progress_enabled()
    with pytest.raises(ValueError, match="enabled"):
        P.set_enabled("yes")


def test_silent_bar_passes_items_and_writes_nothing(capsys):
    bar = P.progress(range(4), enabled=False)
    assert isinstance(bar, P.Silent) and list(bar) == [0, 1, 2, 3] and len(bar) == 4
    with P.progress(total=3, enabled=False) as b:
        b.update(2)
        b.set_postfix(x=1)
        b.set_postfix_str("x")
        b.set_description("d")
    assert b.n == 2
    captured = capsys.readouterr()
    assert captured.err == "" and captured.out == ""


def test_shown_bar_is_tqdm_on_stderr(capsys):
    from tqdm import tqdm

    bar = P.progress(range(3), desc="work", enabled=True, leave=True)
    assert isinstance(bar, tqdm)
    assert list(bar) == [0, 1, 2]
    captured = capsys.readouterr()
    assert "work" in captured.err and "3/3" in captured.err and captured.out == ""


def test_batch_bar_when_asked_and_quiet_in_logs(tmp_path, capsys):
    from nlosjax.config import batch

    cfg = tmp_path / "p.yaml"
    cfg.write_text("data: {simulate: {scan_points: 4, n_samples: 500}}\n"
                   "grid: {shape: [6, 6, 6]}\nmethods: [bp]\nmetrics: {warm: false}\n")
    batch.run_batch([cfg], tmp_path / "a", show_progress=True, report=False)
    captured = capsys.readouterr()
    assert "nlosjax run" in captured.err and "1/1" in captured.err  # the bar, on stderr
    assert "[1/1] p/bp-" in captured.out  # the per-run line, on stdout
    # not a terminal (pytest captures stderr): no bar, just the lines
    batch.run_batch([cfg], tmp_path / "b", report=False)
    captured = capsys.readouterr()
    assert captured.err == "" and "[1/1] p/bp-" in captured.out
    batch.run_batch([cfg], tmp_path / "c", report=False, quiet=True)
    captured = capsys.readouterr()
    assert captured.err == "" and captured.out == ""
