"""benchmarks/discordant_by_complexity.py on a small made-up evaluation: its counts are the paired outcomes."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

from torchbc.maze import get_domain

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "discordant_by_complexity.py"
_spec = importlib.util.spec_from_file_location("discordant_by_complexity", SCRIPT)
dbc = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("discordant_by_complexity", dbc)
_spec.loader.exec_module(dbc)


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
