"""docs/openpi.md, run: every `chi0` command of the kai0/openpi walk-through, read from the page itself and
run in its order on a LeRobot-written v2.1 dataset shaped like kai0's (cameras top_head, hand_left,
hand_right), then checked.

The test substitutes only what a test machine lacks: a few estimator steps, a stand-in for the lab's
openpi server (openpi's serving loop over openpi-client's codec, `openpi_server.py`), fake Piper firmware on
a virtual CAN bus and fake cameras. The merge section (issue 28 §1) is skipped here: its commands run in
that work's own tests.
"""

from __future__ import annotations

import json
import re
import shlex
import shutil
from pathlib import Path

import numpy as np
import pytest

from chi0.cli.main import main
from chi0.data import open_dataset

openpi_msgpack = pytest.importorskip("openpi_client.msgpack_numpy")
pytest.importorskip("piper_sdk")  # the Piper step drives chi0's real driver against fake firmware
pytestmark = pytest.mark.slow  # about 40 s: an estimator on camera frames, 18 short AV1 encodes, two deploy runs
from .openpi_server import OpenpiStandIn  # noqa: E402  (needs openpi-client)

DOC = Path(__file__).resolve().parents[2] / "docs" / "openpi.md"
RENAME = {"observation.images.top": "observation.images.top_head",
          "observation.images.left_wrist": "observation.images.hand_left"}
MAX_DELTA = 0.05


def doc_commands(text: str) -> list[str]:
    """The `chi0 …` commands of the page's bash blocks, continuation lines joined, merge section left out."""
    text = re.sub(r"<!-- openpi-merge-section BEGIN.*?<!-- openpi-merge-section END -->", "", text, flags=re.S)
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        for cmd in block.replace("\\\n", " ").splitlines():
            if cmd.strip().startswith("chi0 "):
                commands.append(" ".join(cmd.split()))
    return commands


def doc_csv(text: str) -> str:
    return re.search(r"```csv\n(.*?)```", text, flags=re.S).group(1)


def kai0_shaped(v21: Path, out: Path) -> Path:
    """The LeRobot 0.3.3 fixture with kai0's camera names, `hand_right` a copy of `hand_left`'s stream."""
    shutil.copytree(v21, out, ignore=shutil.ignore_patterns("*.md", "*.py", "*.safetensors", "lerobot_*"))
    right = "observation.images.hand_right"
    for old, new in RENAME.items():
        (out / "videos" / "chunk-000" / old).rename(out / "videos" / "chunk-000" / new)
    shutil.copytree(out / "videos" / "chunk-000" / RENAME["observation.images.left_wrist"],
                    out / "videos" / "chunk-000" / right)

    def renamed(d: dict) -> dict:
        d = {RENAME.get(k, k): v for k, v in d.items()}
        items = list(d.items())
        at = [k for k, _ in items].index(RENAME["observation.images.left_wrist"]) + 1
        return dict([*items[:at], (right, d[RENAME["observation.images.left_wrist"]]), *items[at:]])

    info = json.loads((out / "meta" / "info.json").read_text())
    info["features"] = renamed(info["features"])
    info["total_videos"] = 9
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    lines = [json.loads(x) for x in (out / "meta" / "episodes_stats.jsonl").read_text().splitlines()]
    (out / "meta" / "episodes_stats.jsonl").write_text(
        "".join(json.dumps({**x, "stats": renamed(x["stats"])}) + "\n" for x in lines))
    tasks = [json.loads(x) for x in (out / "meta" / "tasks.jsonl").read_text().splitlines()]
    (out / "meta" / "tasks.jsonl").write_text("".join(json.dumps({**t, "task": "fold the towel"
                                                                  if t["task_index"] == 0 else t["task"]}) + "\n"
                                                      for t in tasks))
    episodes = [json.loads(x) for x in (out / "meta" / "episodes.jsonl").read_text().splitlines()]
    (out / "meta" / "episodes.jsonl").write_text("".join(json.dumps(
        {**e, "tasks": ["fold the towel" if t == "transfer the cube" else t for t in e["tasks"]]}) + "\n"
        for e in episodes))
    return out


class ToTarget:
    """An openpi-style policy: `infer(obs)` -> 50 actions from the observed state toward a far target
    (1 rad away, so the safety layer's per-tick limit has something to limit)."""

    def __call__(self, obs: dict) -> dict:
        state = np.asarray(obs["state"], np.float32)
        w = np.linspace(0.02, 1.0, 50, dtype=np.float32)[:, None]
        return {"actions": (1 - w) * state + w * (state + 1.0)}


def test_the_walkthrough_runs_as_written(lerobot_fixtures, tmp_path, monkeypatch, capsys):
    from chi0.deploy.robots.piper_fake import FakePiperFirmware

    text = DOC.read_text()
    commands = doc_commands(text)
    assert [c.split()[1:3] for c in commands] == [
        ["data", "info"], ["advantage", "annotate"], ["advantage", "train"], ["advantage", "label"],
        ["data", "mirror"], ["data", "time-scale"], ["data", "info"], ["deploy", "--policy"], ["deploy", "--policy"]]
    monkeypatch.chdir(tmp_path)
    kai0_shaped(lerobot_fixtures / "v21_aloha_video", tmp_path / "data" / "towel")
    (tmp_path / "stages.csv").write_text(doc_csv(text))
    channels = [f"vcan_walkthrough_{i}" for i in range(2)]
    firmwares = [FakePiperFirmware(ch).start() for ch in channels]
    try:
        with OpenpiStandIn(ToTarget()) as server:
            for cmd in commands:
                cmd = (cmd.replace("--steps 2000", "--steps 3").replace("--steps 3000", "--steps 60")
                       .replace("ws://127.0.0.1:8000", f"ws://127.0.0.1:{server.port}")
                       .replace("piper:left=can0,right=can1",
                                f"piper:left={channels[0]},right={channels[1]},interface=virtual,stale=0.3,"
                                "hold=2,bus=2")
                       .replace("--max-delta 0.05", f"--max-delta {MAX_DELTA}"))
                cmd = re.sub(r"/dev/video\d+", "fake", cmd)
                assert main(shlex.split(cmd)[1:]) == 0, cmd
            observations = server.observations
    finally:
        for fw in firmwares:
            fw.stop()
    out = capsys.readouterr().out
    assert "LeRobot v2.1" in out

    # Stage Advantage: v2.1 with the prompt suffix in tasks.jsonl and the per-frame columns
    adv = open_dataset(tmp_path / "data" / "towel_adv")
    assert adv.version == "v2.1" and {"advantage", "advantage_indicator", "stage_index"} <= set(adv.features)
    tasks = [json.loads(x)["task"] for x in (adv.root / "meta" / "tasks.jsonl").read_text().splitlines()]
    assert {t.rsplit(", Advantage: ", 1)[0] for t in tasks} == {"fold the towel", "insert the peg"}
    assert {t.rsplit(", Advantage: ", 1)[1] for t in tasks} == {"positive", "negative"}
    flags = adv.columns()["advantage_indicator"]
    assert all(adv.task_of(i).endswith("positive" if flags[i] else "negative") for i in range(adv.num_frames))
    stage = adv.columns()["stage_index"]
    for s in range(3):  # top 30 % per stage, exactly round(0.3 n)
        assert flags[stage == s].sum() == round(0.3 * (stage == s).sum())

    # mirror then time-scale: v2.1, originals first, copies marked, values as the reference's mirror
    train = open_dataset(tmp_path / "data" / "towel_train")
    mirror = open_dataset(tmp_path / "data" / "towel_adv_mirror")
    assert train.version == mirror.version == "v2.1" and mirror.num_episodes == 6
    rows = [json.loads(x) for x in (train.root / "meta" / "episodes.jsonl").read_text().splitlines()]
    assert [r.get("augmentation") for r in rows[6:]] == ["time_scale"] * 3 and train.num_episodes == 9
    m = mirror.episode(3)["observation.state"]
    np.testing.assert_array_equal(m, np.concatenate([adv.episode(0)["observation.state"][:, 7:],
                                                     adv.episode(0)["observation.state"][:, :7]], axis=1))
    np.testing.assert_array_equal(mirror.episode(3)["advantage_indicator"], adv.episode(0)["advantage_indicator"])
    src = rows[6]["source_episode"]
    np.testing.assert_array_equal(train.episode(6)["action"], mirror.episode(src)["action"][::2])

    # deploy: openpi's request layout, the indicator in the prompt, chunks through the smoothing buffer
    assert observations and all(set(o) == {"state", "images", "prompt"} for o in observations)
    assert all(o["prompt"].endswith(", Advantage: positive") for o in observations)
    piper = [o for o in observations if o["images"]]
    assert piper and all(o["prompt"] == "fold the towel, Advantage: positive" for o in piper)
    assert all(set(o["images"]) == {"top_head", "hand_left", "hand_right"} for o in piper)
    assert all(img.ndim == 3 and img.shape[0] == 3 and img.dtype == np.uint8
               for o in piper for img in o["images"].values())
    for run in ("dry_run", "towel"):
        result = json.loads((tmp_path / "runs" / run / "deploy_result.json").read_text())
        ep = result["episodes"][0]
        assert result["indicator"] == "positive" and result["config"]["buffer"] == "smoothing", run
        assert ep["chunks_integrated"] >= 2, (run, ep)
    assert result["clock"] == "wall"  # the Piper run: the server's chunks jump 1 rad; the safety layer limits them
    assert ep["actions_clipped"] > 0 and ep["step_change"] <= MAX_DELTA * np.sqrt(14) + 1e-6, ep
    assert ep["stopped"] is None and ep["send_errors"] == 0, ep
