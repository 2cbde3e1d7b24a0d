"""Console scripts: one line for a user's mistake or a missing extra, the traceback only on request."""

from __future__ import annotations

import importlib.metadata
import re
from pathlib import Path

import pytest

from lsp import entry


def test_every_installed_command_goes_through_the_entry_module() -> None:
    scripts = {
        ep.name: ep.value
        for ep in importlib.metadata.distribution("lsp-fumet").entry_points
        if ep.group == "console_scripts"
    }
    assert set(scripts) == set(entry.COMMANDS)
    for prog, target in scripts.items():
        assert target == f"lsp.entry:{prog.replace('-', '_')}", prog
        assert callable(getattr(entry, prog.replace("-", "_")))


MISTAKES = [
    ("lsp-export", ["--checkpoint", "{bad}", "--out", "{tmp}/m.onnx"], "{bad}: not a readable torch file"),
    ("fumet-train", ["--config", "{tmp}/missing.json"], "{tmp}/missing.json"),
    ("fumet-eval", ["--checkpoint", "{bad}", "--data-path", "{tmp}", "--split", "synth"], "{bad}"),
    ("fumet-calibrate", ["--checkpoint", "{bad}"], "{bad}"),
    ("fumet-synth", ["--out", "/proc/no/such", "--sequences", "1", "--frames", "2"], "/proc/no"),
]


@pytest.mark.parametrize(("prog", "argv", "message"), MISTAKES)
def test_user_mistakes_end_in_one_line(
    prog: str, argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"garbage, not a checkpoint")
    fill = {"bad": str(bad), "tmp": str(tmp_path)}
    args = [a.format(**fill) for a in argv]
    assert entry.run(prog, args) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ": error: " in ln]
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), err
    assert message.format(**fill) in lines[0]
    assert "Traceback" not in err
    with pytest.raises(entry.USER_ERRORS):
        entry.run(prog, [*args, "--debug"])


def test_a_missing_extra_names_the_extra(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "needs_heavy.py").write_text("import a_package_that_is_not_installed\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(entry.COMMANDS, "heavy", entry.Command("heavy", "needs_heavy:main", "train"))
    assert entry.run("heavy", ["--help"]) == 3
    assert capsys.readouterr().err.strip() == (
        "heavy: needs the 'train' extra (a_package_that_is_not_installed is not installed): "
        "pip install 'lsp-fumet[train]'"
    )
    # A missing module of the project itself is a bug: it is not dressed up as an extra.
    monkeypatch.setitem(entry.COMMANDS, "broken", entry.Command("broken", "fumet.no_such:main", "train"))
    with pytest.raises(ModuleNotFoundError):
        entry.run("broken", [])


@pytest.mark.parametrize("prog", sorted(entry.COMMANDS))
def test_help(prog: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        entry.run(prog, ["--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert text.startswith("usage:")
    assert not re.search(r"\(default: [^)]*\) \(default:", text), "a default stated twice"
    # A lone --no-X switch "(default: True)" reads backwards; --X/--no-X pairs state X's default.
    for before, name in re.findall(r"(\S+) --no-([a-z-]+) [^-]*\(default: True\)", text):
        assert before == f"--{name},", f"--no-{name}: a switch with a backwards default"
