"""Usage: python scripts/oracle_fit_dir.py DATA OUT_FIT_DIR

Diagnostic only: ground-truth bone rotations written as `fit` outputs, so that stage 2's `fit` teacher
reads the truth (an oracle teacher: it separates the VAE's own error from its teacher's)."""
import json
import sys
from pathlib import Path

data, out = Path(sys.argv[1]), Path(sys.argv[2])
for clip in sorted((data / "clips").iterdir()):
    gt = json.loads((clip / "ground_truth.json").read_text())
    frames = [{"frame": t, "bone_rotations_euler_xyz": r} for t, r in enumerate(gt["bone_rotations_euler_xyz"])]
    (out / clip.name).mkdir(parents=True, exist_ok=True)
    (out / clip.name / "poses.json").write_text(json.dumps({"frames": frames}))
print("wrote", len(list(out.iterdir())))
