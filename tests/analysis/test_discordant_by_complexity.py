"""torchbc.analysis.discordant (`torchbc analyze discordant`) on a small made-up evaluation: its counts are the
paired outcomes; bad input is one line."""

from __future__ import annotations

from pathlib import Path

from torchbc.analysis import discordant as dbc
from torchbc.cli.main import main
from torchbc.maze import get_domain


def test_thirds_count_the_discordant_tasks(tmp_path: Path) -> None:
    seeds = list(range(1_000_000, 1_000_012))
    comp = {m.seed: m.complexity for m in get_domain("complex").tasks(seeds)}
    order = sorted(seeds, key=lambda s: comp[s])
    hardest = set(order[-4:])
    rows = ["method,task_seed,solved,evaluations"]
    for s in seeds:  # I2S solves exactly the four most complex mazes, SPIRIT all the others
        rows.append(f"ns_spirit,{s},{int(s not in hardest)},100")
        rows.append(f"ns_spirit_i2s,{s},{int(s in hardest)},100")
    (tmp_path / "complex").mkdir()
    (tmp_path / "complex" / "per_task.csv").write_text("\n".join(rows) + "\n")
    lines = dbc.report(tmp_path, "complex")
    table = [ln for ln in lines if ln.startswith("| low") or ln.startswith("| middle") or ln.startswith("| high")]
    assert len(table) == 3
    counts = [tuple(int(x) for x in ln.split("|")[6].split("/")) for ln in table]
    assert sum(a for a, _ in counts) == 4 and sum(b for _, b in counts) == 8
    assert counts[0][0] == 0 and counts[2][0] >= 1  # the most complex mazes are in the upper thirds
    assert "only ns_spirit_i2s solves" in lines[-2]


def test_the_command_prints_the_report_and_refuses_bad_folders(tmp_path: Path, capsys) -> None:
    seeds = list(range(1_000_000, 1_000_006))
    rows = ["method,task_seed,solved,evaluations"]
    rows += [f"{m},{s},{(s + i) % 2},100" for s in seeds for i, m in enumerate(("ns_spirit", "ns_spirit_i2s"))]
    (tmp_path / "simple").mkdir()
    (tmp_path / "simple" / "per_task.csv").write_text("\n".join(rows) + "\n")
    assert main(["analyze", "discordant", "--eval", str(tmp_path), "--targets", "simple"]) == 0
    assert "## simple (6 tasks): ns_spirit_i2s vs ns_spirit by maze complexity" in capsys.readouterr().out
    for argv, says in (
        (["--eval", str(tmp_path / "none")], "is not a folder"),
        (["--eval", str(tmp_path), "--targets", "complex"], "does not exist"),
        (["--eval", str(tmp_path), "--targets", "nowhere"], "invalid choice"),
    ):
        assert main(["analyze", "discordant", *argv]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and says in err and len(err.splitlines()) == 1, err
