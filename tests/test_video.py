"""Episode videos: the frame layout, the evaluators' schedule, TensorBoard, and
`mvd-cluster video`, checked by decoding what was written."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from cluster_helpers import cli_here

from actors.evaluator import Evaluator
from actors.offline import export_policy
from actors.video import FAILED_RGB, EpisodeVideo, read_video
from learner.core import Learner
from mvd.checkpoint import save_checkpoint
from mvd.config import RunConfig, decisions_per_episode, preset
from mvd.envs import obs_spec_of

RUN = "vid"


def smoke(tmp_path: Path, **evaluator: object) -> RunConfig:
    return preset("smoke", run_id=RUN, runs_dir=str(tmp_path), evaluator=evaluator)


def test_frames_show_the_cameras_side_by_side_upscaled_and_a_failed_one_grey() -> None:
    rng = np.random.default_rng(0)
    obs = {c: rng.integers(0, 256, (6, 84, 84), dtype=np.uint8) for c in ("a", "b", "c")}
    v = EpisodeVideo(("a", "b", "c"), 84, title="t")
    v.add(obs, ("a", "c"), step=0, steps=2, reward=-1.0, success=False)
    v.finish(obs, ("a", "b", "c"), success=True)
    assert len(v) == 2 and v.scale == 4 and v.side == 336
    assert v.width % 16 == 0 and v.height % 16 == 0 and v.width >= 3 * 336
    obs["a"][:] = 0  # the video keeps copies of the frames
    f = v.frame(0)
    assert f.shape == (v.height, v.width, 3)
    top, x_a = 26, 8
    newest_a = np.random.default_rng(0).integers(0, 256, (6, 84, 84), dtype=np.uint8)
    newest_a = newest_a[-3:].transpose(1, 2, 0)  # the newest frame of a stack of two
    panel_a = f[top : top + 336, x_a : x_a + 336]
    assert np.array_equal(panel_a[::4, ::4], newest_a)  # 4x nearest neighbour
    assert np.array_equal(panel_a[3::4, 3::4], newest_a)
    x_b = x_a + 336 + 8
    corner_b = f[top : top + 40, x_b : x_b + 40].reshape(-1, 3)
    assert (corner_b == FAILED_RGB).all()  # b failed at decision 0: grey
    assert not np.array_equal(v.frame(1)[top : top + 40, x_b : x_b + 40], corner_b)


def test_a_small_single_camera_frame_is_as_wide_as_its_text() -> None:
    """One 32 px camera is a 320 px panel: the title and the status line decide the width."""
    from PIL import Image, ImageDraw

    obs = {"first_person": np.full((3, 32, 32), 200, dtype=np.uint8)}
    title = "panda-reach-single-first_person-s0   cameras first_person   policy v5388"
    v = EpisodeVideo(("first_person",), 32, title=title)
    v.add(obs, ("first_person",), step=49, steps=50, reward=-0.123, success=True)
    v.finish(obs, ("first_person",), success=True)
    assert v.side == 320 and v.width > 320 + 2 * 8
    probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    status = "end of episode (1 steps)   return -0.12   success yes"
    assert v.width >= max(probe.textlength(t, font=v.font) for t in (title, status)) + 16
    f = v.frame(1)
    right = f[:, v.width - 8 :].reshape(-1, 3)
    assert (right == (18, 18, 18)).all()  # nothing drawn into the right margin: it fits


def evaluator_with_weights(cfg: RunConfig) -> tuple[Evaluator, Learner]:
    ev = Evaluator(cfg, ("cam_a", "cam_b"))
    learner = Learner(cfg, ev.spec)
    ev.on_weights(learner.weights_message())
    ev.on_progress(learner.progress_message({}))
    return ev, learner


def test_evaluators_record_every_kth_and_the_final_evaluation(tmp_path: Path) -> None:
    cfg = dataclasses.replace(smoke(tmp_path, video_every=3), total_steps=1000)
    ev, learner = evaluator_with_weights(cfg)
    p = learner.progress_message({})
    for step in (0, 200, 400, 600, 800, 1000):
        ev.on_progress(dataclasses.replace(p, env_steps=step))
        ev.evaluate(episodes=1)
    ev.close()
    videos = sorted(f.name for f in (tmp_path / RUN / "videos").iterdir())
    # evaluations 1 and 4 by the schedule, 6 because it is at the budget (the final one)
    assert videos == [f"eval-all-step{s:09d}.mp4" for s in (0, 600, 1000)]
    frames, (w, h), fps = read_video(tmp_path / RUN / "videos" / videos[0])
    assert len(frames) == decisions_per_episode(cfg) + 1  # every decision and the final obs
    assert (w, h) == frames[0].shape[1::-1] and w % 16 == 0 and h % 16 == 0 and fps == 10
    assert ev.last_video is not None and ev.last_video.frames == len(frames)
    events = list((tmp_path / RUN / "tb").glob("events.out.tfevents.*.eval-all"))
    assert len(events) == 1 and events[0].stat().st_size > 10_000  # three GIFs
    ev2, learner = evaluator_with_weights(smoke(tmp_path / "done", video_every=5))
    for step, done in ((0, False), (200, False), (300, True)):
        ev2.on_progress(dataclasses.replace(p, env_steps=step, done=done))
        ev2.evaluate(episodes=1)
    ev2.close()
    videos = sorted(f.name for f in (tmp_path / "done" / RUN / "videos").iterdir())
    assert videos == [f"eval-all-step{s:09d}.mp4" for s in (0, 300)]  # the 1st and the done


def test_video_every_0_records_nothing_and_a_failed_write_fails_no_evaluation(
    tmp_path: Path,
) -> None:
    ev, _ = evaluator_with_weights(smoke(tmp_path / "off", video_every=0))
    ev.evaluate(episodes=1)
    ev.close()
    assert not (tmp_path / "off" / RUN / "videos").exists()
    ev, _ = evaluator_with_weights(smoke(tmp_path / "bad"))
    (tmp_path / "bad" / RUN).mkdir(parents=True)
    (tmp_path / "bad" / RUN / "videos").write_text("a file where the folder should be")
    r = ev.evaluate(episodes=1)
    ev.close()
    assert r.episodes == 1 and ev.last_video is None


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An exported policy of a fresh smoke learner (no training needed to film it)."""
    runs = tmp_path_factory.mktemp("runs")
    cfg = smoke(runs)
    learner = Learner(cfg, obs_spec_of(cfg.env))
    state = {**learner.state_dict(), "config": cfg.to_dict()}
    save_checkpoint(runs / RUN / "checkpoints", 0, state, keep=2)
    out = runs / "exported"
    export_policy(runs / RUN, out)
    return out


def test_mvd_cluster_video_renders_one_episode(exported: Path, tmp_path: Path) -> None:
    out = tmp_path / "x.mp4"
    r = cli_here(
        "video",
        str(exported),
        "--cameras",
        "cam_b,cam_a",
        "--fail",
        "cam_b@3-10",
        "--seed",
        "4",
        "--out",
        str(out),
    )
    assert r.returncode == 0, r.stderr
    frames, (w, h), _ = read_video(out)
    assert len(frames) == 21 and f"{len(frames)} frames {w}x{h}" in r.stdout
    assert "one episode of up to 20 env steps, 2 camera(s) drawn per step" in r.stderr
    v = EpisodeVideo(("cam_a", "cam_b"), 16, title="")
    assert (w, h) == (v.width, v.height)
    x_b, top = 8 + v.side + 8, 26
    grey = frames[5][top + 20 : top + 60, x_b + 10 : x_b + 60].reshape(-1, 3).astype(float)
    assert np.abs(grey.mean(0) - FAILED_RGB).max() < 12  # cam_b failed at decision 5 (lossy)
    live = frames[12][top + 20 : top + 60, x_b + 10 : x_b + 60].reshape(-1, 3).astype(float)
    assert np.abs(live.mean(0) - FAILED_RGB).max() > 30  # and back at decision 12
    bad = cli_here("video", str(exported), "--out", str(tmp_path / "x.gif"))
    assert bad.returncode == 2 and "--out" in bad.stderr


def test_an_onlooker_camera_is_drawn_but_never_given_to_the_policy(
    exported: Path, tmp_path: Path
) -> None:
    """`video --cameras cam_a --onlooker cam_b`: both panels, and the episode is the one the
    policy plays on cam_a alone (same return, same success)."""
    alone, watched = tmp_path / "alone.mp4", tmp_path / "watched.mp4"
    a = cli_here("video", str(exported), "--cameras", "cam_a", "--seed", "3", "--out", str(alone))
    w = cli_here(
        "video", str(exported), "--cameras", "cam_a", "--onlooker", "cam_b", "--seed", "3",
        "--out", str(watched),
    )  # fmt: skip
    assert a.returncode == 0 and w.returncode == 0, a.stderr + w.stderr
    assert "1 camera(s) drawn per step" in a.stderr and "2 camera(s) drawn" in w.stderr
    assert a.stdout.split("cameras cam_a: ")[1] == w.stdout.split("cameras cam_a: ")[1]
    frames, (width, _), _ = read_video(watched)
    assert width == EpisodeVideo(("cam_a", "cam_b"), 16, title="").width
    assert width > read_video(alone)[1][0]
    v = EpisodeVideo(("cam_a", "cam_b"), 16, title="")
    x_b, top = 8 + v.side + 8, 26
    panel = frames[0][top : top + v.side, x_b : x_b + v.side].reshape(-1, 3).astype(float)
    assert np.abs(panel.mean(0) - FAILED_RGB).max() > 30 and panel.std() > 5  # a live image
    same = cli_here("video", str(exported), "--cameras", "cam_a", "--onlooker", "cam_a")
    assert same.returncode == 2 and "--onlooker='cam_a' is invalid" in same.stderr
    assert "allowed cameras of cam_b" in same.stderr
    every = cli_here("video", str(exported), "--onlooker", "cam_b")
    assert every.returncode == 2 and "every camera of smoke" in every.stderr
