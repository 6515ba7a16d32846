"""arvrm-make-human-corpus: Ego4D layout read back by read_ego4d, keypoints on the rendered hand,
presence, determinism, resuming a killed run."""

import colorsys
import dataclasses
import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

pytest.importorskip("mujoco")
av = pytest.importorskip("av")

from lerobot_arvrm.human import clean_narration, read_ego4d  # noqa: E402
from lerobot_arvrm.human.corpus import (  # noqa: E402
    CorpusConfig,
    CorpusError,
    VideoRenderer,
    draw_video_spec,
    is_dropped_narration,
    make_corpus,
)
from lerobot_arvrm.human.corpus import generate as generate_module  # noqa: E402
from lerobot_arvrm.human.keypoints import LEFT, RIGHT  # noqa: E402

# push and reach with 3 actions each: narration 1 of push and 2 of reach are written as ones the
# reader drops (one "#unsure", one "#O"), the other four are kept.
TASKS = "push,reach"
SEED = 3


def _config(root, **overrides) -> CorpusConfig:
    """The tiny test corpus: 2 tasks x 1 video x 3 actions, 96x96 at 10 fps (~12 s each)."""
    small = CorpusConfig(
        root=root,
        tasks=TASKS,
        variants_per_task=1,
        actions_per_video=3,
        resolution="96",
        fps=10.0,
        seed=SEED,
        workers=1,
        progress=False,
    )
    return dataclasses.replace(small, **overrides)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    """The tiny corpus, made by the command line."""
    root = tmp_path_factory.mktemp("corpus") / "ego4d"
    cfg = _config(root)
    argv = [
        "--root", str(root), "--tasks", cfg.tasks, "--variants-per-task", "1",
        "--actions-per-video", "3", "--resolution", cfg.resolution, "--fps", "10",
        "--seed", str(SEED), "--workers", "1", "--no-progress",
    ]  # fmt: skip
    assert generate_module.main(argv) == 0
    return root


def _specs():
    return {
        s.video_uid: s
        for s in (draw_video_spec(t, 0, SEED, num_actions=3) for t in TASKS.split(","))
    }


def _decode(path) -> np.ndarray:
    with av.open(str(path)) as container:
        return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])


def test_read_ego4d_gets_one_clip_per_kept_narration(corpus):
    root = corpus
    specs = _specs()
    assert sorted(p.stem for p in (root / "v2" / "full_scale").iterdir()) == sorted(specs)
    clips, report = read_ego4d(root)

    # the generator's drop markers are exactly what the reader drops
    assert report.counts == {"unsure": 1, "other_person": 1}
    assert [is_dropped_narration(t, 0, i) for t in TASKS.split(",") for i in range(3)] == [
        False, True, False, False, False, True,
    ]  # fmt: skip
    assert report.kept == len(clips) == 4
    for clip in clips:
        spec = specs[clip.video_path.stem]
        index = int(clip.clip_id.rsplit("_", 1)[1])
        action = spec.actions[index]
        # the task string is the action's narration, cleaned
        synonyms = {clean_narration(f"#C C {text}").text for text in action.texts}
        assert any(clip.text.startswith(s) for s in synonyms), (clip.text, synonyms)
        # the +-1.75 s window around the narration holds the whole manipulation
        _, t_contact, t_release, _ = spec.timeline[index]
        assert clip.start_sec <= t_contact and t_release <= clip.end_sec
        assert clip.duration_sec == pytest.approx(3.5)


def test_ground_truth_lies_on_the_rendered_hand(corpus):
    root = corpus
    specs = _specs()
    rng = np.random.default_rng(0)
    on_skin, background = [], []
    for uid in specs:
        frames = _decode(root / "v2" / "full_scale" / f"{uid}.mp4")
        with np.load(root / "ground_truth" / f"{uid}.npz") as gt:
            assert float(gt["fps"]) == 10.0 and int(gt["width"]) == int(gt["height"]) == 96
            keypoints, present, pixels = gt["keypoints"], gt["present"], gt["pixels"]
        n = len(frames)
        assert keypoints.shape == (n, 2, 21, 3) and keypoints.dtype == np.float32
        assert present.shape == (n, 2) and present.dtype == bool
        assert pixels.shape == (n, 2, 21, 2) and pixels.dtype == np.float32
        assert present.any() and not keypoints[~present].any() and not pixels[~present].any()
        # canonical x, y are the pixel positions over the frame size
        np.testing.assert_allclose(keypoints[present][..., :2] * 96, pixels[present], atol=1e-3)
        for i, hand in zip(*np.nonzero(present), strict=True):
            for joint in (0, 5, 9, 13, 17):  # wrist and knuckles: on the back of the hand
                u, v = pixels[i, hand, joint].astype(int)
                if 0 <= u < 96 and 0 <= v < 96:
                    on_skin.append(_is_skin(frames[i, v, u]))
            background.append(_is_skin(frames[i, rng.integers(96), rng.integers(96)]))
    # skin-coloured: reddish hue (skin tones), not grey/blue/green tables or named colours
    assert np.mean(on_skin) > 0.9, np.mean(on_skin)
    assert np.mean(background) < 0.3, np.mean(background)


def _is_skin(rgb) -> bool:
    h, s, v = colorsys.rgb_to_hsv(*(np.asarray(rgb) / 255.0))
    return h <= 0.12 and s > 0.2 and v > 0.15


def test_present_only_when_in_view():
    spec = draw_video_spec("push", 0, SEED, acting="right", idle_hand="away", start_away=True)
    renderer = VideoRenderer(spec, 96, 96)
    t_contact = spec.timeline[0][1]
    renderer.pose(0.0)
    at_start = renderer.truth()
    renderer.pose(t_contact)
    at_contact = renderer.truth()
    # the acting hand comes into view from the lap; the idle one stays there, zero-filled
    assert not at_start.present[RIGHT] and at_contact.present[RIGHT]
    assert not at_start.present[LEFT] and not at_contact.present[LEFT]
    assert not at_contact.keypoints[LEFT].any() and not at_contact.pixels[LEFT].any()
    u, v = at_contact.pixels[RIGHT].T
    assert ((u >= 0) & (u < 96) & (v >= 0) & (v < 96)).mean() > 0.5

    resting = draw_video_spec("push", 0, SEED, acting="right", idle_hand="resting")
    renderer = VideoRenderer(resting, 96, 96)
    renderer.pose(resting.timeline[0][1])
    assert renderer.truth().present.all()


def test_same_seed_same_ground_truth_and_other_seed_differs():
    def truth(seed):
        spec = draw_video_spec("drawer-open", 1, seed)
        renderer = VideoRenderer(spec, 96, 96)
        out = []
        for t in (0.5, spec.timeline[0][1], spec.timeline[-1][2]):
            renderer.pose(t)
            out.append(renderer.truth().keypoints)
        return spec, np.stack(out)

    spec_a, a = truth(SEED)
    spec_b, b = truth(SEED)
    spec_c, c = truth(SEED + 1)
    assert spec_a.video_uid == spec_b.video_uid != spec_c.video_uid
    assert spec_a.narrations == spec_b.narrations
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


class Kill(Exception):
    pass


def test_killed_run_resumes_without_duplicates(tmp_path, corpus, monkeypatch):
    reference_root = corpus
    root = tmp_path / "ego4d"
    real_render = generate_module.render_video
    calls = []

    def render_then_die(*args, **kwargs):
        if calls:
            raise Kill  # killed while the second video renders
        calls.append(real_render(*args, **kwargs))
        return calls[-1]

    monkeypatch.setattr(generate_module, "render_video", render_then_die)
    with pytest.raises(Kill):
        make_corpus(_config(root))
    monkeypatch.setattr(generate_module, "render_video", real_render)
    assert not root.exists()  # the corpus appears at --root only once it is complete
    build = tmp_path / ".ego4d.corpus-work" / "corpus"
    assert not (build / "ego4d.json").exists()  # metadata only once every video is there
    assert len(list((build / "v2" / "full_scale").iterdir())) == 1
    # a temp file of a write the kill interrupted
    (build / "ground_truth" / f".{calls[0].video_uid}.npz.tmp999").write_bytes(b"torn")

    result = make_corpus(_config(root))
    assert len(result.rendered) == 1 and result.rendered[0].video_uid != calls[0].video_uid
    for sub in ("v2/full_scale", "ground_truth"):
        names = sorted(p.name for p in (root / sub).iterdir())
        assert names == sorted(p.name for p in (reference_root / sub).iterdir())
    # identical to the uninterrupted corpus: metadata, clips and ground truth
    for name in ("ego4d.json", "v2/annotations/narration.json"):
        assert json.loads((root / name).read_text()) == json.loads(
            (reference_root / name).read_text()
        )
    assert [c.clip_id for c in read_ego4d(root)[0]] == [
        c.clip_id for c in read_ego4d(reference_root)[0]
    ]
    for path in (root / "ground_truth").iterdir():
        with np.load(path) as mine, np.load(reference_root / "ground_truth" / path.name) as ref:
            np.testing.assert_array_equal(mine["keypoints"], ref["keypoints"])

    # a finished corpus reruns as a no-op; other arguments are refused
    assert make_corpus(_config(root)).rendered == []
    with pytest.raises(CorpusError, match="other arguments.*fps"):
        make_corpus(_config(root, fps=15.0))


def test_a_corpus_of_the_previous_layout_is_refused_then_rebuilt_with_overwrite(tmp_path):
    """Before the job framework the corpus was written in place, marked by .arvrm-corpus/config.json."""
    root = tmp_path / "ego4d"
    (root / ".arvrm-corpus").mkdir(parents=True)
    (root / ".arvrm-corpus" / "config.json").write_text("{}")
    (root / "ego4d.json").write_text("{}")
    with pytest.raises(CorpusError, match="made by an older arvrm-make-human-corpus"):
        make_corpus(_config(root))
    result = make_corpus(_config(root, overwrite=True))
    assert result.videos == 2 and (root / ".arvrm-corpus" / "info.json").is_file()


def test_the_metadata_names_each_narrated_action_and_its_moments(corpus):
    from lerobot_arvrm.human.corpus import action_at, corpus_actions

    specs, actions = _specs(), corpus_actions(corpus)
    clips, _ = read_ego4d(corpus)
    for clip in clips:
        spec, index = specs[clip.video_path.stem], int(clip.clip_id.rsplit("_", 1)[1])
        t_start, t_contact, t_release, t_end = spec.timeline[index]
        action, progress = action_at(actions[spec.video_uid], clip.start_sec + clip.duration_sec / 2)
        assert (action["performs"], action["name"]) == (spec.actions[index].performs, spec.actions[index].name)
        assert 0 < progress < 1.5
        # (the metadata rounds the moments to 0.1 ms)
        assert action_at(actions[spec.video_uid], t_start + 1e-3)[1] == pytest.approx(0, abs=2e-3)
        assert action_at(actions[spec.video_uid], t_release)[1] == pytest.approx(1, abs=2e-3)
    # push alternates pushing and pulling back: two actions, each named for itself
    push = next(s for s in specs.values() if s.task == "push")
    assert [a["performs"] for a in actions[push.video_uid]] == ["push", "push-back", "push"]
    assert action_at(actions[push.video_uid], push.timeline[0][3] + 0.01) is None  # between actions


def test_plate_slide_moves_the_plate_into_its_cabinet_under_the_hand():
    spec = draw_video_spec("plate-slide", 0, SEED, num_actions=2, acting="right", idle_hand="away")
    assert [a.performs for a in spec.actions] == ["plate-slide", "plate-slide-back"]
    assert all("into" in t for t in spec.actions[0].texts) and all("out" in t for t in spec.actions[1].texts)
    renderer = VideoRenderer(spec, 96, 96)
    cabinet = renderer.model.body("plate_cabinet").pos
    slide = spec.actions[0]
    _, t_contact, t_release, _ = spec.timeline[0]
    tips = [8, 12]  # the "relaxed" grip's fingertips
    right = renderer._sites[RIGHT]
    for t in np.linspace(t_contact, t_release, 5):
        renderer.pose(t)
        plate = renderer.data.body("plate").xpos.copy()
        grip = renderer.data.site_xpos[right[tips]].mean(0)
        assert np.linalg.norm(grip - (plate + slide.contact)) < 0.02, t
    assert abs(plate[1] - cabinet[1]) < 0.03 and abs(plate[0] - cabinet[0]) < 0.05  # inside at the release
    renderer.pose(spec.timeline[0][0])
    assert renderer.data.body("plate").xpos[1] < cabinet[1] - 0.15  # out in front at the start
    renderer.close()


def test_a_corpus_without_action_ground_truth_is_named(tmp_path):
    from lerobot_arvrm.human.corpus import corpus_actions

    (tmp_path / "ego4d.json").write_text(json.dumps({"videos": [{"video_uid": "a", "arvrm_corpus": {"task": "push"}}]}))
    with pytest.raises(CorpusError, match=r"ego4d.json: no action ground truth .*make the corpus again"):
        corpus_actions(tmp_path)


@pytest.mark.parametrize("task", ["basket-place", "basket-place-two"])
def test_basket_videos_put_each_grocery_in_the_basket_under_the_hand_and_take_it_out(task):
    """LIBERO's motions, over both hands and the groceries the seed draws: the hand holds each
    grocery while it moves, each ends on the basket's floor inside its walls, one put in first
    stays there while the next goes in, and taking out returns a grocery to where it started."""
    from lerobot_arvrm.human.corpus.scenes import BASKET_FLOOR, BASKET_INNER, GRIP_POINTS

    count = 2 if task == "basket-place-two" else 1
    for variant, acting in ((0, "right"), (1, "left"), (2, "right"), (3, "left")):
        spec = draw_video_spec(task, variant, SEED, num_actions=2 * count + 1, acting=acting, idle_hand="away")
        assert [a.performs for a in spec.actions] == ["basket-place"] * count + ["basket-take-out"] * count + ["basket-place"]
        assert all("basket" in t for a in spec.actions if a.performs == "basket-place" for t in a.texts)
        renderer = VideoRenderer(spec, 64, 64)
        basket = renderer.model.body("basket").pos
        sites = renderer._sites[RIGHT if acting == "right" else LEFT]
        starts, inside = {}, {}
        for index, (action, (_, t_contact, t_release, _)) in enumerate(zip(spec.actions, spec.timeline, strict=True)):
            renderer.pose(t_contact - 1e-3)
            starts.setdefault(action.part, renderer.data.body(action.part).xpos.copy())
            tips = list(GRIP_POINTS[action.grip][0])
            for t in np.linspace(t_contact, t_release, 5):
                renderer.pose(t)
                part = renderer.data.body(action.part).xpos
                grip = renderer.data.site_xpos[sites[tips]].mean(0)
                assert np.linalg.norm(grip - (part + action.contact)) < 0.02, (variant, index, t)
            inside[action.part] = action.performs == "basket-place"  # where the releases so far left them
            for item, is_in in inside.items():
                pos = renderer.data.body(item).xpos
                in_walls = all(abs(pos[:2] - basket[:2]) < BASKET_INNER) and pos[2] > BASKET_FLOOR
                assert in_walls == is_in, (variant, index, item, pos, basket)
                if not is_in and item in starts:
                    np.testing.assert_allclose(pos, starts[item], atol=1e-6)
        if count == 2:  # side by side in the basket, and apart on the table
            renderer.pose(spec.timeline[1][2])
            a, b = renderer.data.body("item0").xpos, renderer.data.body("item1").xpos
            assert abs(a[0] - b[0]) > 0.08
            assert np.linalg.norm(starts["item0"][:2] - starts["item1"][:2]) > 0.1
        renderer.close()


def test_libero_goals_map_onto_the_corpus_tasks_that_show_them():
    from lerobot_arvrm.human.corpus import libero_corpus_task
    from lerobot_arvrm.human.corpus.scenes import resolve_tasks

    basket = "basket_1_contain_region"
    assert libero_corpus_task([("ketchup_1", basket)]) == "basket-place"
    assert libero_corpus_task([("alphabet_soup_1", basket), ("tomato_sauce_1", basket)]) == "basket-place-two"
    assert libero_corpus_task([("white_mug_1", "plate_1")]) == "pick-place"
    assert libero_corpus_task([("book_1", "desk_caddy_1_back_contain_region")]) is None
    assert libero_corpus_task([("a_1", basket), ("b_1", "plate_1")]) is None  # no video does both
    # The default corpus is Meta-World's twelve tasks, as before the LIBERO motions came.
    assert resolve_tasks(CorpusConfig.tasks) == resolve_tasks("mt10,dial-turn,plate-slide")
    assert resolve_tasks("all") == resolve_tasks("metaworld,libero")
