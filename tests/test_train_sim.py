"""Training on sim demos with no data given: the demo set is collected once (shared), then CAE -> features ->
MTRNN run on it; the CAE grid PNGs are written and the same command reuses the demo set."""

from __future__ import annotations

import cv2
import pytest

pytestmark = pytest.mark.slow

ARGS = ["train", "env=fast", "collect.trials=1", "collect.ingredients=[plain]", "collect.heats=[190]",
        "collect.progress=false", "train.cae_epochs=1", "train.mtrnn_epochs=3", "train.progress=false",
        "env.image_size=32", "data.image_size=32", "model.cae.image_size=32"]


def test_train_on_auto_collected_demos(cli, tmp_path):
    r = cli(*ARGS)
    assert r.returncode == 0, r.stderr[-3000:]
    s = r.summary
    assert s["stages"] == ["cae", "features", "mtrnn"] and s["epochs"] == {"cae": 1, "mtrnn": 3}
    assert s["io_dim"] == 68 and s["episodes"] == 1
    assert set(s["final_loss"]["cae"]) == {"whole", "trimmed"}
    for view in ("whole", "trimmed"):
        img = cv2.imread(str(r.run_dir / f"cae_{view}.png"))
        assert img is not None and img.shape[0] == 2 * 32 and img.std() > 1.0  # inputs above reconstructions
    demos = list((tmp_path / "outputs" / "datasets").glob("demos-*"))
    assert len(demos) == 1 and (demos[0] / "meta.json").is_file()
    again = cli(*ARGS, "seed=1")
    assert again.returncode == 0, again.stderr[-3000:]
    assert "1 episodes" in again.stderr and len(list((tmp_path / "outputs" / "datasets").glob("demos-*"))) == 1
