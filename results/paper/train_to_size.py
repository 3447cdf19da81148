"""Train each paper source until |I| + |S| reaches the paper's data size: the smallest multiple of
500 runs that does, found by extending (train.py --resume --runs R) from 500 * ceil(size / 1000).

Kept as the record of how results/paper_scale's trainings were made (train.py is now `torchbc train`);
`torchbc paper run` applies the same rule itself (its default without --train-runs), and finds
these trainings finished."""
import json, math, os, subprocess, sys

OUT = sys.argv[1]
SIZES = {"complex": 20649, "simple_forest": 3836, "simple_open_forest": 2211}
for src, size in SIZES.items():
    folder = os.path.join(OUT, f"train_{src}")
    runs = 500 * math.ceil(size / 1000)
    while True:
        summ = os.path.join(folder, "summary.json")
        if os.path.isfile(summ):
            s = json.load(open(summ))
            have = s["size_I"] + s["size_S"]
            print(f"{src}: {s['runs']} runs -> |I|+|S| = {have} (need {size})", flush=True)
            if s["runs"] >= runs and have >= size:
                break
            runs = max(runs, s["runs"] + 500) if have < size else runs
        cmd = [sys.executable, "train.py", "--source", src, "--runs", str(runs), "--out", folder, "--quiet"]
        if os.path.isfile(os.path.join(folder, "config.toml")):
            cmd.append("--resume")
        print(" ".join(cmd), flush=True)
        subprocess.run(cmd, check=True)
