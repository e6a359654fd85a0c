"""Every command has help text (sqlite-utils test_docs style), and the top-level help lists the core."""

import re
from pathlib import Path

import pytest
from typer.main import get_command

from uavq_cli.cli import app

CORE = ["init", "train-episode", "status", "show-q", "fly-policy"]


def _commands():
    return {name: cmd for name, cmd in get_command(app).commands.items()}


def test_every_registered_command_has_a_docstring():
    assert app.registered_commands
    for info in app.registered_commands:
        text = (info.help or info.callback.__doc__ or "").strip()
        assert len(text) > 15, f"{info.name or info.callback.__name__} has no help text"


@pytest.mark.parametrize("name", sorted(_commands()))
def test_command_help(runner, name):
    cmd = _commands()[name]
    assert (cmd.help or "").strip(), f"uavq {name} has no help"
    for p in cmd.params:
        if getattr(p, "hidden", False) or p.name == "help":
            continue
        if p.param_type_name == "option":
            assert (p.help or "").strip(), f"uavq {name} {p.opts[0]} has no help"
    r = runner.invoke(app, [name, "--help"])
    assert r.exit_code == 0 and "Usage" in r.stdout


def test_top_level_help_lists_the_core_commands(runner):
    r = runner.invoke(app, ["--help"])
    assert r.exit_code == 0
    for name in CORE:
        assert name in r.stdout, name
    assert set(CORE) <= set(_commands())


def test_no_arguments_shows_help(runner):
    r = runner.invoke(app, [])
    assert "Usage" in r.output and "train-episode" in r.output


ROOT = __import__("pathlib").Path(__file__).resolve().parent.parent


def test_makefile_has_the_two_readme_commands_and_ci_calls_make_test():
    make = (ROOT / "Makefile").read_text()
    assert "\ndemo:" in make and "\ntest:" in make
    assert "make test" in (ROOT / ".ci" / "run").read_text()


def test_readme_and_session_format_docs():
    readme = (ROOT / "README.md").read_text()
    assert "make demo" in readme and "make test" in readme
    for cmd in CORE:
        assert f"uavq {cmd}" in readme, cmd
    docs = " ".join(p.read_text() for p in (ROOT / "docs").glob("*.md"))
    assert "journal.jsonl" in docs and "crc32" in docs.lower() and "state.json" in docs


def _help(runner, *args):
    r = runner.invoke(app, [*args, "--help"], env={"COLUMNS": "100"})
    assert r.exit_code == 0, r.output
    return " ".join(re.sub("[│╭╮╰╯─]", " ", r.stdout).split())  # rich's boxes and wrapping undone


@pytest.mark.parametrize("args, shown", [
    (("init",), "Goal cell X,Y [default: the far corner]"),
    (("init",), "[default: 0.5, see docs/epsilon.md]"),
    (("init",), "[default: 90, x points east]"),
    (("init",), "[default: 1, constant as in the paper]"),
    (("init",), "[default: ./sessions]"),
    (("fly-policy",), "[default: the session's start]"),
    (("fly-policy",), "[default: as fast as possible]"),
    (("train-episode",), "[default: 1; with --until-converged: at most 1000]"),
    (("plot",), "[default: the session's figures/]"),
    (("preflight",), "[default: the session's]"),
    (("reproduce",), "[default: 1, constant]"),
])
def test_help_shows_defaults_written_in_the_help_text(runner, args, shown):
    """Rich markup used to eat "[default: …]" and leave "Goal cell X,Y ."."""
    assert shown in _help(runner, *args)


@pytest.mark.parametrize("args", [("export",), ("train-episode",)])
def test_tensorboard_help_names_the_extra_to_install(runner, args):
    """"Needs uavq[tensorboard]." was cut to "Needs uavq." (rich read "[tensorboard]" as a style tag)."""
    assert "Needs uavq[tensorboard]." in _help(runner, *args)


_RICH_TAG = re.compile(r"(\\*)\[([a-z#/@][^[]*?)]")  # rich.markup's tag pattern: an even run of \ before [ opens one


def _all_commands(cmd=None, path=()):
    cmd = cmd or get_command(app)
    yield path, cmd
    for name, sub in getattr(cmd, "commands", {}).items():
        yield from _all_commands(sub, (*path, name))


def test_no_help_text_has_a_bracket_rich_would_eat():
    """Every "[word…]" in a command's or an option's help is written "\\[word…]", so rich prints it."""
    eaten = []
    for path, cmd in _all_commands():
        for where, text in [("", cmd.help)] + [(p.opts[0], getattr(p, "help", None)) for p in cmd.params]:
            eaten += [(" ".join(path), where, m.group(0)) for m in _RICH_TAG.finditer(text or "")
                      if len(m.group(1)) % 2 == 0]
    assert not eaten, eaten


def test_init_help_groups_its_options_into_panels(runner):
    r = runner.invoke(app, ["init", "--help"], env={"COLUMNS": "100"})
    panels = [line.strip("╭─╮ ").rstrip("─") .strip() for line in r.stdout.splitlines() if line.startswith("╭─")]
    assert {"Grid", "Learning", "Controller (PID)", "Simulator", "Drone (MAVLink)"} <= set(panels), panels


def test_top_level_help_lists_commands_in_workflow_order(runner):
    r = runner.invoke(app, ["--help"], env={"COLUMNS": "100"})
    listed = [line.split()[1] for line in r.stdout.splitlines() if line.startswith("│ ") and line[2:3] != " "
              and line.split()[1] in _commands()]
    assert listed[:3] == ["init", "set", "preflight"], listed
    assert listed.index("train-episode") < listed.index("status") < listed.index("plot") < listed.index("reproduce")


def test_the_readme_tour_does_not_collide_with_make_demo():
    """Right after `make demo` (which makes sessions/demo) the tour's first command used to fail."""
    readme = (ROOT / "README.md").read_text()
    tour = readme[readme.index("## A tour"):]
    first_init = re.search(r"\$ uavq init (\S+)", tour).group(1)
    demo = re.search(r"uavq init (\S+) --force", (ROOT / "Makefile").read_text()).group(1)
    assert first_init != demo
    for line in tour[:tour.index("```\n\n")].splitlines():  # nothing the tour runs writes into the working copy
        assert not re.search(r">\s*\S+\.csv", line), line


def _filled(lines: list[str], width: int) -> None:
    """Each line but the last holds as many words as fit: a reflowed paragraph, not the docstring's own
    line breaks (which end a line early, e.g. ``…fence, timeouts,`` / ``backend and URL)``)."""
    for line, nxt in zip(lines, lines[1:]):
        assert len(line) + 1 + len(nxt.split()[0]) > width, f"line ends early:\n{line}\n{nxt}"


REFLOWED = ("set", "preflight", "mocap", "history", "check", "rebuild")


def test_the_command_list_reflows_each_description_to_the_terminal(runner):
    out = runner.invoke(app, ["--help"], env={"COLUMNS": "80"}).output.splitlines()
    col = next(ln for ln in out if ln.startswith("│ init ")).index("Create")
    width = len(out[0]) - col - 2  # the column ends one space before the panel's right border
    for name in REFLOWED:
        i = next(i for i, ln in enumerate(out) if ln.startswith(f"│ {name} "))
        entry = [out[i][col:-1].rstrip()]
        for ln in out[i + 1:]:
            if not ln.startswith("│ " + " " * (col - 2)) or not ln[col:-1].strip():
                break
            entry.append(ln[col:-1].rstrip())
        assert len(entry) >= 2, name
        _filled(entry, width)


def test_preflight_help_gives_descriptions_a_reasonable_width(runner):
    out = runner.invoke(app, ["preflight", "--help"], env={"COLUMNS": "80"}).output.splitlines()
    wait = next(ln for ln in out if ln.startswith("│ --wait "))
    assert len(wait) - wait.index("Wait") >= 40  # was 27: the range [0.1<=x<=3600] widened the metavar column
    assert "0.1 to 3600" in "".join(out)


def test_no_module_has_an_invalid_escape_sequence():
    """``"\\["`` in a help string is a DeprecationWarning today (a SyntaxWarning on Python 3.12+) and an
    error later: rich's escaped bracket must be written ``"\\\\["``."""
    import warnings
    from pathlib import Path

    import uavq_cli

    for path in sorted(Path(uavq_cli.__file__).parent.rglob("*.py")):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            compile(path.read_text(encoding="utf-8"), str(path), "exec")


def _tour_transcript() -> list[tuple[str, list[str]]]:
    """The README tour's first block up to its first command shown without output: (command, output)."""
    readme = (ROOT / "README.md").read_text()
    tour = readme[readme.index("## A tour"):]
    block = tour[tour.index("```console\n") + len("```console\n"):tour.index("\n```", tour.index("```console"))]
    steps: list[tuple[str, list[str]]] = []
    for line in block.splitlines():
        if line.startswith("$ "):
            steps.append((line[2:].split("  #")[0].strip(), []))
        elif steps and line.strip():
            steps[-1][1].append(line)
    return steps[:next(i for i, (_, out) in enumerate(steps) if not out)]


def test_the_readme_tour_shows_real_output(cli, root):
    """The tour run literally (in the folder holding ./sessions, as after `make demo`): every line it shows
    is what uavq prints, an absolute path shortened only with an explicit `…` (the folder it ran in)."""
    here = str(root.parent)
    steps = _tour_transcript()
    assert [c.split()[1] for c, _ in steps][:3] == ["init", "train-episode", "train-episode"]
    for command, shown in steps:
        args = command.split()[1:]
        r = cli(*args)
        assert r.exit_code == 0, (command, r.output)
        real = [ln.rstrip() for ln in r.output.splitlines() if ln.strip()]
        expected = [ln.replace("…", here) for ln in shown]
        if args[0] == "list":  # as after `make demo`: its demo row too (not trained here: 1202 steps)
            assert shown[1].split()[:4] == ["demo", "48", "1202", "yes"], shown
            stamp = re.compile(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d UTC$")
            expected = [stamp.sub("", ln) for ln in expected if not ln.startswith("demo ")]
            real = [stamp.sub("", ln) for ln in real]
        assert real == expected, command


def _user_docs():
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _tables(text: str):
    """Each markdown table outside code fences, as a list of (line number, line)."""
    table, fenced = [], False
    for n, line in enumerate(text.splitlines() + [""], 1):
        fenced ^= line.startswith("```")
        if not fenced and line.startswith("|"):
            table.append((n, line.strip()))
        elif table:
            yield table
            table = []


@pytest.mark.parametrize("path", _user_docs(), ids=lambda p: p.name)
def test_every_docs_table_has_one_header_and_a_separator(path):
    """docs/planning.md had a table with no separator row (rendered as text) and one whose header was
    repeated as its first data row."""
    for table in _tables(path.read_text()):
        (n, header), rest = table[0], table[1:]
        assert rest and re.fullmatch(r"\|(\s*:?-+:?\s*\|)+", rest[0][1]), f"{path.name}:{n}: no separator row"
        columns = header.count("|")
        for m, row in rest:
            assert row != header, f"{path.name}:{m}: the header repeated as a row"
            assert row.replace("\\|", "").count("|") == columns, f"{path.name}:{m}: not {columns - 1} columns"


def test_docs_speak_of_the_tool_not_of_its_tracker():
    """"Recommended until issue 20": a reader of the docs has no issue tracker."""
    for path in _user_docs():
        for n, line in enumerate(path.read_text().splitlines(), 1):
            assert not re.search(r"\bissues?\b", line, re.I), f"{path.name}:{n}: {line}"


def test_the_readme_quick_example_is_the_recommended_mode_and_flies_what_it_says(cli):
    """README's "quick" line recommended `--planning sweep --epsilon 0.1` after docs/planning.md had moved
    on to `rmax --epsilon 0`; its "~N flown moves" is checked against `reproduce` with the same flags."""
    line = next(ln for ln in (ROOT / "README.md").read_text().splitlines() if ln.startswith("$ uavq init quick "))
    flags = line[2:].split("  #")[0].split()[3:]
    recommended = re.search(r"\*\*Recommended: `([^`]+)`", (ROOT / "docs" / "planning.md").read_text()).group(1)
    assert flags == recommended.split(), (flags, recommended)
    claimed = int(re.search(r"~(\d+) flown moves", line).group(1))
    r = cli("reproduce", *flags, "--seeds", "40", "--episodes", "50", "--json")
    assert r.exit_code == 0, r.output
    measured = __import__("json").loads(r.output)["until_converged"]["moves"]["median"]
    assert abs(measured - claimed) <= 0.1 * claimed, (claimed, measured)


def _console(path: Path):
    """Every `$ command` in a doc's console blocks, with the lines it is shown printing."""
    text, steps = path.read_text(), {}
    for block in re.findall(r"```console\n(.*?)\n```", text, re.S):
        command = None
        for line in block.splitlines():
            if line.startswith("$ "):
                command = line[2:].split("  #")[0].strip()
                steps[command] = []
            elif command is not None:
                steps[command].append(line)
    return steps


SHOWN = [  # (doc, command, what the doc's session was made with)
    ("guide-analysis.md", "uavq reproduce", ()),
    ("guide-analysis.md", "uavq reproduce --seeds 100 --json", ()),
    ("guide-analysis.md", "uavq reproduce --goal 6,5", ()),
    ("guide.md", "uavq history demo | head -4", ("init demo", "train-episode demo -n 3 --quiet")),
    ("guide.md", "uavq history demo --episodes | head -4", ("init demo", "train-episode demo -n 3 --quiet")),
]


@pytest.mark.parametrize("doc, command, setup", SHOWN, ids=[f"{d}:{c}" for d, c, _ in SHOWN])
def test_the_guides_show_real_output(cli, doc, command, setup):
    """docs/guide.md showed episodes of 88/34/91 steps where seed 0 flies 30/92/59; guide-analysis.md's
    reproduce table had no "batteries to converge" row and printed 875–1164.1 for 875.0–1164.1."""
    shown = _console(ROOT / "docs" / doc)[command]
    for s in setup:
        assert cli(*s.split()).exit_code == 0, s
    argv, _, head = command.partition(" | head -")
    r = cli(*argv.split()[1:])
    real = [ln.rstrip() for ln in r.output.splitlines() if ln.strip()]
    if head:
        real = real[:int(head)]
    if argv.endswith("--json"):  # the doc folds it onto fewer lines
        assert __import__("json").loads("\n".join(shown)) == __import__("json").loads(r.output)
        return
    took = re.compile(r" in \d+\.\d+ s$")  # the one number that is the machine's, not uavq's
    assert [took.sub("", ln) for ln in real] == [took.sub("", ln) for ln in shown], command
