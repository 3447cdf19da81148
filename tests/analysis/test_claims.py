"""The claims table (torchbc.analysis.claims, design §10.2) on small synthetic evaluations whose verdicts are
known: R1 is judged against the paper's methods only, the autoencoder has a row of its own."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from torchbc.analysis.claims import PAPER_METHODS, claims, markdown


def fake_eval(root: Path, solved: dict[str, dict[str, list[bool]]]) -> Path:
    """A combined evaluation folder: per target its per_task.csv, and the combined summary.json claims reads."""
    targets = []
    for target, methods in solved.items():
        (root / target).mkdir(parents=True)
        lines = ["method,task_seed,solved,evaluations"]
        stats = {}
        for label, xs in methods.items():
            lines += [f"{label},{1_000_000 + i},{int(x)},{500 if x else 10000}" for i, x in enumerate(xs)]
            p = float(np.mean(xs))
            stats[label] = {"solved_fraction": p, "stderr": float(np.sqrt(p * (1 - p) / len(xs)))}
        (root / target / "per_task.csv").write_text("\n".join(lines) + "\n")
        targets.append({"target": target, "methods": stats, "settings": {"search": {"max_evals": 10000}}})
    summary = {"format": "torchbc.evaluate-combined", "targets": targets, "folders": list(solved)}
    (root / "summary.json").write_text(json.dumps(summary))
    return root


def runs(n_solved: int, n: int = 60) -> list[bool]:
    return [i < n_solved for i in range(n)]


def test_r1_counts_the_papers_methods_and_the_autoencoder_has_its_own_row(tmp_path: Path) -> None:
    # complex: the autoencoder is highest, I2S far above every paper method; complex_open: I2S below SPIRIT.
    solved = {
        "complex": {
            "fitness": runs(5),
            "ns_spirit": runs(10),
            "ns_spirit_xs": runs(8),
            "ns_spirit_i2s": runs(40),
            "ns_autoencoder": runs(55),
        },
        "complex_open": {"fitness": runs(5), "ns_spirit": runs(30), "ns_spirit_i2s": runs(29)},
        "simple_open_forest": {
            "fitness": runs(8),
            "ns_spirit": runs(10),
            "ns_spirit_i2s@simple_forest": runs(45),
            "ns_spirit_i2s@simple_open_forest": runs(50),  # another source's I2S: not a rival in R1
            "ns_autoencoder@simple_forest": runs(44),
            "ns_autoencoder@simple_open_forest": runs(59),
        },
    }
    rows = claims(str(fake_eval(tmp_path / "e", solved)), None)
    by_id = {r.id: r for r in rows if r.id}
    r1 = by_id["R1"]
    assert "ns_spirit_xs" in r1.claim and "autoencoder" not in r1.claim
    assert r1.verdict == "highest in 2/3 targets; significantly above every paper method in 2/3"
    assert "complex: ns_spirit_i2s 66.7 ± 6.1, closest ns_spirit +50.0" in r1.measured  # not the autoencoder
    ae = next(r for r in rows if "extension" in r.claim)
    assert ae.id == "" and "complex: ns_autoencoder +25.0" in ae.measured
    assert "simple_open_forest: ns_autoencoder@simple_forest -1.7" in ae.measured  # paired with the same source
    assert ae.verdict == "autoencoder significantly ahead in 1/2, behind in 0/2"
    assert by_id["R2"].verdict == "i2s ahead in 1/1, significantly in 1/1"
    assert {"R3", "R4", "R5", "R6"} <= set(by_id)
    assert [r.id for r in rows if r.id] == sorted(r.id for r in rows if r.id)
    text = markdown(rows)
    assert text.splitlines()[0].startswith("| id | claim") and "| R1 |" in text


def test_paper_methods_are_figure_6s_without_i2s() -> None:
    assert PAPER_METHODS == ("fitness", "ns_xy", "ns_action_history", "ns_spirit", "ns_spirit_xs")
