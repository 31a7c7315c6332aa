"""Progress for people: one closing line per piece of work when piped, nothing with --quiet."""

from __future__ import annotations

import time

from twoxplat import console


def test_piped_progress_is_one_line_per_piece_of_work(capsys, monkeypatch):
    monkeypatch.setattr(console, "is_interactive", lambda: False)
    assert list(console.track(range(17), "loading images", unit="images")) == list(range(17))
    with console.progress("optimising", 40, "steps") as advance:
        for i in range(40):
            advance(status=f"loss {1 / (i + 1):.3f}")
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 2
    assert lines[0].startswith("[2xplat] loading images: 17/17 images in ") and "images/s)" in lines[0]
    assert lines[1].startswith("[2xplat] optimising: 40/40 steps in ") and lines[1].endswith(", loss 0.025")


def test_heartbeat_while_piped_and_no_double_timing_line(capsys, monkeypatch):
    monkeypatch.setattr(console, "is_interactive", lambda: False)
    monkeypatch.setattr(console, "HEARTBEAT_S", 0.0)
    with console.stage("render"):
        with console.progress("render", 3, "views") as advance:
            advance()
            time.sleep(0.001)
            advance()
            advance()
    lines = capsys.readouterr().err.splitlines()
    # two heartbeats for the unfinished steps, one closing line, and no separate "render: N s" line
    assert [line.split(":")[1].split(" so far")[0].strip() for line in lines[:-1]] == ["1/3 views", "2/3 views"]
    assert lines[-1].startswith("[2xplat] render: 3/3 views in ")
    with console.stage("pose metrics"):
        pass
    assert capsys.readouterr().err.startswith("[2xplat] pose metrics: ")


def test_quiet_prints_nothing(capsys):
    console.set_quiet(True)  # the level of the moment; tests/conftest.py restores it after the test
    assert sum(console.track(range(5), "x")) == 10
    with console.progress("y", 2) as advance:
        advance(2, status="done")
    assert capsys.readouterr().err == ""


def test_module_progress_counts_forward_passes_and_removes_its_hooks(capsys, monkeypatch):
    import torch

    monkeypatch.setattr(console, "is_interactive", lambda: False)
    net = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.ReLU(), torch.nn.Linear(2, 1))
    with console.module_progress([net[0], net[2]], "net: forward pass"):
        net(torch.ones(1, 2))
    assert capsys.readouterr().err.startswith("[2xplat] net: forward pass: 2/2 layers in ")
    assert not net[0]._forward_hooks and not net[2]._forward_hooks
    net(torch.ones(1, 2))  # no progress block open: nothing is reported
    assert capsys.readouterr().err == ""


def test_nested_reports(capsys, monkeypatch):
    """Piped: only the outer report speaks. On a terminal: the inner one is a row of the same live display (rich
    allows one live display at a time)."""
    import io

    from rich.console import Console

    monkeypatch.setattr(console, "is_interactive", lambda: False)
    with console.progress("scenes", 2, "scenes") as outer:
        for _ in range(2):
            assert list(console.track(range(3), "EPA", unit="steps")) == [0, 1, 2]
            outer()
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("[2xplat] scenes: 2/2 scenes in ")
    monkeypatch.undo()
    monkeypatch.setattr(console, "err_console", Console(file=io.StringIO(), force_terminal=True, width=100))
    with console.progress("scenes", 2, "scenes") as outer:
        for _ in range(2):
            with console.progress("EPA", 3, "steps") as inner:
                inner(3)
            outer()
    assert "scenes" in console.err_console.file.getvalue()
