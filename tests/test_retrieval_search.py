"""HumanWindowIndex: the paper's language + visual score, its two-stage search, faiss, persistence.

Constructed corpora use orthonormal basis vectors, so every cosine in a test is known exactly:
``e(i)`` is the i-th basis vector and ``mix(c, i, j)`` has cosine ``c`` with ``e(i)`` and 0 with
every other ``e(t)``, t != j.
"""

import logging
import math
import subprocess
import sys

import pytest
import torch
import torch.nn.functional as F

from lerobot_arvrm.retrieval import HumanWindowIndex, IndexMismatchError, measure_recall
from lerobot_arvrm.retrieval import search as search_module
from lerobot_arvrm.retrieval import text_index as text_index_module
from lerobot_arvrm.retrieval.search import ShortlistCache
from lerobot_arvrm.retrieval.text_index import ExactTexts, FaissTexts

D_TEXT, D_VISUAL = 8, 16
BACKENDS = ("exact", "faiss")


def e(i: int, dim: int = D_VISUAL) -> torch.Tensor:
    return F.one_hot(torch.tensor(i), dim).float()


def mix(c: float, i: int, j: int, dim: int = D_VISUAL) -> torch.Tensor:
    return c * e(i, dim) + math.sqrt(1 - c * c) * e(j, dim)


def corpus(texts: list[torch.Tensor], episodes: list[tuple[int, list[torch.Tensor]]]) -> dict:
    """Index inputs from ``episodes``: (text id, frames) each, stored one after the other."""
    return {
        "text_embeddings": torch.stack(texts),
        "frame_text": torch.tensor([text for text, frames in episodes for _ in frames]),
        "frame_visual": torch.stack([frame for _, frames in episodes for frame in frames]),
        "frame_episode": torch.tensor([ep for ep, (_, frames) in enumerate(episodes) for _ in frames]),
    }


def query(steps: list[torch.Tensor], valid: list[bool] | None = None, text=None):
    """One robot sample: (query_text (1, D_l), query_visual (1, T, D_v), query_valid (1, T))."""
    text = e(0, D_TEXT) if text is None else text
    valid = [True] * len(steps) if valid is None else valid
    return text[None], torch.stack(steps)[None], torch.tensor([valid])


QUERY_STEPS = [e(t) for t in range(4)]  # robot window, T = 4


@pytest.fixture
def matches():
    """A full match, a text-only match, a visual-only match and a weaker text (T = 4)."""
    return corpus(
        texts=[e(0, D_TEXT), mix(0.5, 0, 1, D_TEXT), e(2, D_TEXT)],
        episodes=[
            (0, [e(10)] * 6),  # frames 0-5: query's text, unrelated frames
            (0, [e(11), *QUERY_STEPS]),  # frames 6-10: query's text and, ending at 10, its frames
            (2, list(QUERY_STEPS)),  # frames 11-14: other text, query's frames
            (1, [e(12)] * 3),  # frames 15-17: text of cosine 0.5
        ],
    )


@pytest.mark.parametrize("backend", BACKENDS)
def test_full_match_first_then_visual_only_then_language_only(matches, backend):
    index = HumanWindowIndex(**matches, window=4, backend=backend)
    result = index.search(*query(QUERY_STEPS), k=3)
    # full match: 1 + 4 steps of cosine 1; visual only: 0 + 4; then the many windows of score 1
    # (the query's text, no visual match) tie and come in frame order.
    assert result.frame_indices.tolist() == [[10, 14, 0]]
    torch.testing.assert_close(result.scores, torch.tensor([[5.0, 4.0, 1.0]]))
    torch.testing.assert_close(result.language, torch.tensor([[1.0, 0.0, 1.0]]))
    torch.testing.assert_close(result.visual, torch.tensor([[4.0, 4.0, 0.0]]))
    assert result.paired_steps.tolist() == [[4, 4, 1]]  # frame 0 starts its episode


@pytest.mark.parametrize("backend", BACKENDS)
def test_padded_query_steps_are_left_out_of_the_visual_sum(backend):
    # A matches the query at its two padded steps; B matches the valid steps better.
    inputs = corpus(
        texts=[e(0, D_TEXT)],
        episodes=[
            (0, [QUERY_STEPS[0], QUERY_STEPS[1], mix(0.5, 2, 8), mix(0.5, 3, 8)]),  # A: frames 0-3
            (0, [e(9), e(9), mix(0.6, 2, 8), mix(0.6, 3, 8)]),  # B: frames 4-7
        ],
    )
    index = HumanWindowIndex(**inputs, window=4, backend=backend)
    result = index.search(*query(QUERY_STEPS, valid=[False, False, True, True]), k=2)
    assert result.frame_indices.tolist() == [[7, 3]]  # counting padded steps would put A (3.0) first
    torch.testing.assert_close(result.visual, torch.tensor([[1.2, 1.0]]))
    assert result.paired_steps.tolist() == [[2, 2]]


def episode_start_corpus() -> dict:
    """A: a 2-frame episode whose preceding frames (another episode) continue the match."""
    return corpus(
        texts=[e(0, D_TEXT), e(2, D_TEXT)],
        episodes=[
            (1, [e(9), e(9), QUERY_STEPS[0], QUERY_STEPS[1]]),  # Z: frames 0-3
            (0, [QUERY_STEPS[2], QUERY_STEPS[3]]),  # A: frames 4-5, exact match of the last 2 steps
            (0, [mix(0.9, t, 8) for t in range(4)]),  # B: frames 6-9, cosine 0.9 at every step
        ],
    )


def test_episode_start_padding_is_left_out_of_the_visual_sum():
    index = HumanWindowIndex(**episode_start_corpus(), window=4, backend="exact")
    result = index.search(*query(QUERY_STEPS), k=2)
    # B: 1 + 4 * 0.9 = 4.6; A: 1 + 2 = 3 (reaching back into Z would give A 5).
    assert result.frame_indices.tolist() == [[9, 5]]
    assert result.paired_steps.tolist() == [[4, 2]]
    torch.testing.assert_close(result.scores, torch.tensor([[4.6, 3.0]]))


def test_vis_sum_normalize_averages_over_paired_steps():
    index = HumanWindowIndex(**episode_start_corpus(), window=4, backend="exact", vis_sum_normalize=True)
    result = index.search(*query(QUERY_STEPS), k=2)
    # The mean cosine is 1.0 for A's two steps against 0.9 for B's four: A now ranks first.
    assert result.frame_indices.tolist() == [[5, 9]]
    torch.testing.assert_close(result.visual, torch.tensor([[1.0, 0.9]]))


def test_valid_units_drop_windows_but_keep_their_frames_as_history(matches):
    valid_units = torch.ones(18, dtype=torch.bool)
    valid_units[10] = False  # the full match's last frame, e.g. no hand visible
    valid_units[11] = False  # the first frame of the visual-only match's window
    index = HumanWindowIndex(**matches, window=4, backend="exact", valid_units=valid_units)
    result = index.search(*query(QUERY_STEPS), k=2)
    assert result.frame_indices.tolist() == [[14, 0]]
    assert result.paired_steps[0, 0] == 4
    torch.testing.assert_close(result.visual[0, 0], torch.tensor(4.0))


@pytest.mark.parametrize("backend", BACKENDS)
def test_shortlist_takes_whole_texts_in_language_order(backend):
    t = [e(0), e(1)]  # T = 2
    inputs = corpus(
        texts=[mix(0.9, 0, 1, D_TEXT), mix(0.8, 0, 2, D_TEXT)],
        episodes=[(0, [e(9)] * 3), (1, [t[0], t[1], t[0], t[1]])],  # text 0: frames 0-2; text 1: 3-6
    )
    text, visual, valid = query(t)
    # 3 units fill the shortlist with text 0 alone, though text 1 has better windows (0.8 + 2).
    first = HumanWindowIndex(**inputs, window=2, shortlist=3, backend=backend).search(text, visual, valid, k=3)
    assert sorted(first.frame_indices[0].tolist()) == [0, 1, 2]
    # One more unit takes all of text 1; its two equal best windows tie, the first frame wins.
    second = HumanWindowIndex(**inputs, window=2, shortlist=4, backend=backend).search(text, visual, valid, k=2)
    assert second.frame_indices.tolist() == [[4, 6]]
    torch.testing.assert_close(second.scores, torch.tensor([[2.8, 2.8]]))


@pytest.mark.parametrize("backend", BACKENDS)
def test_equal_texts_break_ties_by_text_id(backend):
    # Eight ids, one embedding; only text 0's window fails to match, and it comes last in frame order.
    episodes = [(text, QUERY_STEPS[2:]) for text in range(1, 8)] + [(0, [e(9), e(9)])]
    inputs = corpus(texts=[e(0, D_TEXT)] * 8, episodes=episodes)
    index = HumanWindowIndex(**inputs, window=2, shortlist=2, backend=backend)
    result = index.search(*query(QUERY_STEPS[2:]), k=1)
    assert result.frame_indices.tolist() == [[14]]  # text 0 alone fills the shortlist; frame 14 < 15


def opposite_action_corpus() -> dict:
    """Text 0 is the instruction's own action, text 1 the opposite one (cosine 0.98 to the
    instruction): its windows match the robot's frames, text 0's match nothing."""
    return corpus(
        texts=[e(0, D_TEXT), mix(0.98, 0, 1, D_TEXT), e(2, D_TEXT)],
        episodes=[(0, [e(9)] * 3), (1, list(QUERY_STEPS)), (2, list(QUERY_STEPS))],  # frames 0-2, 3-6, 7-10
    )


@pytest.mark.parametrize("backend", BACKENDS)
def test_language_margin_keeps_the_opposite_actions_windows_out(backend):
    inputs = opposite_action_corpus()
    without = HumanWindowIndex(**inputs, window=4, backend=backend).search(*query(QUERY_STEPS), k=2)
    assert without.frame_indices.tolist() == [[6, 10]]  # the visual term picks the opposite action
    within = HumanWindowIndex(**inputs, window=4, backend=backend, language_margin=0.01).search(*query(QUERY_STEPS), k=2)
    assert within.frame_indices.tolist() == [[0, 1]]  # text 0's windows alone, though they match nothing
    wider = HumanWindowIndex(**inputs, window=4, backend=backend, language_margin=0.05).search(*query(QUERY_STEPS), k=2)
    assert wider.frame_indices[0, 0] == 6  # text 1 is within 0.05: its matching window wins again


@pytest.mark.parametrize("backend", BACKENDS)
def test_language_margin_takes_the_next_texts_when_its_texts_hold_fewer_than_k_windows(backend):
    inputs = opposite_action_corpus()
    result = HumanWindowIndex(**inputs, window=4, backend=backend, language_margin=0.0).search(*query(QUERY_STEPS), k=5)
    # Text 0's 3 windows, then 2 of text 1 (the next text): its match (6) and the first of its
    # windows that tie at 0.98 (3); never text 2's, whose windows match as well as 6.
    assert sorted(result.frame_indices[0].tolist()) == [0, 1, 2, 3, 6]


def margin_reference(inputs: dict, text, visual, valid, k: int, margin: float, shortlist: int) -> torch.Tensor:
    """(B, k) top windows by the rule written out: texts by language (ties by id), those within
    ``margin`` of the best until ``shortlist`` windows, and after them the next ones until k."""
    units_of = torch.bincount(inputs["frame_text"], minlength=len(inputs["text_embeddings"]))
    scores = reference_scores(inputs, torch.ones(len(inputs["frame_text"]), dtype=torch.bool), text, visual, valid, True)
    top = []
    for b in range(len(text)):
        language = inputs["text_embeddings"] @ text[b]
        order = sorted((i for i in range(len(language)) if units_of[i] > 0), key=lambda i: (-float(language[i]), i))
        taken, held = [], 0
        for i in order:
            if held >= k and (held >= shortlist or language[i] < language[order[0]] - margin):
                break
            taken.append(i)
            held += int(units_of[i])
        allowed = torch.isin(inputs["frame_text"], torch.tensor(taken))
        top.append(scores[b].masked_fill(~allowed, -math.inf).topk(k).indices)
    return torch.stack(top)


@pytest.mark.parametrize("backend", ["fp32", "bf16", "int8", "faiss"])
@pytest.mark.parametrize("margin", [0.0, 0.05, 0.3])
def test_language_margin_search_equals_the_rule_written_out(backend, margin):
    inputs = random_corpus(seed=11, texts=60, episodes=120, clusters=3)
    queries = random_queries(seed=12, batch=10, window=3, text_embeddings=inputs["text_embeddings"])
    # Every search asks for a few texts first and must widen until the margin is closed; faiss
    # probes all its lists (with fewer it is approximate, and recall is measure_recall's).
    index = HumanWindowIndex(**inputs, window=3, shortlist=40, backend="faiss" if backend == "faiss" else "exact",
                             vis_sum_normalize=True, language_margin=margin, nlist=4, nprobe=4)  # fmt: skip
    if backend != "faiss":
        index._texts = ExactTexts(index.text_embeddings, index.text_unit_offsets.diff() > 0, scan=backend)
    found = index.search(*queries, k=4).frame_indices
    assert found.tolist() == margin_reference(inputs, *queries, k=4, margin=margin, shortlist=40).tolist()


def test_language_margin_is_closed_only_past_a_bf16_scans_ceiling(monkeypatch):
    """A bf16 scan may rank a text just inside the margin below one just outside it; its ceiling
    bounds the texts it left out. Until that bound is past the margin the search must widen."""
    texts = [e(0, D_TEXT), mix(0.95, 0, 1, D_TEXT), mix(0.93, 0, 2, D_TEXT), mix(0.5, 0, 3, D_TEXT)]
    texts += [mix(0.3, 0, 4, D_TEXT)] * 4  # so that the first scan asks for fewer than all texts
    episodes = [(0, [e(9)]), (1, [e(9)]), (2, [QUERY_STEPS[3]]), (3, [e(9)] * 30), *[(t, [e(9)]) for t in range(4, 8)]]
    # The shortlist's 4 windows are reached at text 3, outside the margin: it must not end the search.
    index = HumanWindowIndex(**corpus(texts, episodes), window=4, shortlist=4, backend="exact", language_margin=0.08)
    scan = index._texts.candidates
    calls = []

    def bf16_like(queries, k, nprobe):  # first: texts 0, 1, 3 (text 2, 0.93, left out under a ceiling of 0.94)
        calls.append(k)
        return (torch.tensor([[0, 1, 3]]), torch.tensor([0.94])) if len(calls) == 1 else scan(queries, k, nprobe)

    monkeypatch.setattr(index._texts, "candidates", bf16_like)
    result = index.search(*query(QUERY_STEPS), k=1)
    assert len(calls) == 2  # 0.94 is not below the cutoff 1 - 0.08: a text left out may lie within it
    assert result.frame_indices.tolist() == [[2]]  # text 2's window, the visual match


@pytest.mark.parametrize("videos_per_task", [3, 10, 30])
def test_the_default_margin_keeps_each_ladder_instruction_to_its_own_actions_narrations(videos_per_task):
    """The narrations of a generated corpus (arvrm-make-human-corpus's default seed), cleaned as
    arvrm-convert-human cleans them, embedded by the text encoder the demo trains with: within
    the policy's default margin of the best of them, each ladder task's training instruction finds
    narrations of its own action only, not the opposite one's ("take the plate out" for "slide
    the plate in"). Here the smallest gap is 0.077 (drawer-open); a converted corpus keeps only
    the clips whose hands MediaPipe finds, and at 10 videos per task it lost plate-slide's best
    narration, leaving a gap of 0.032 (benchmarks/results/corpus_dose.md measures them)."""
    from lerobot_arvrm.configuration_arvrm import ARVRMConfig
    from lerobot_arvrm.envs.paraphrases import training_instruction
    from corpus_narrations import demo_text_encoder, narrations_by_action

    from lerobot_arvrm.human.corpus.scenes import METAWORLD_TASKS

    performs = narrations_by_action(METAWORLD_TASKS, videos_per_task)  # the demo's corpus
    texts = sorted(performs)
    encoder = demo_text_encoder()
    margin = ARVRMConfig().retrieval_language_margin
    with torch.no_grad():
        embeddings = F.normalize(encoder(texts).float(), dim=-1)
        for task in ("button-press-topdown", "door-open", "plate-slide", "drawer-close", "drawer-open"):
            query = F.normalize(encoder([training_instruction(f"{task}-v3")]).float(), dim=-1)[0]
            language = embeddings @ query
            within = [texts[i] for i in (language >= language.max() - margin).nonzero().squeeze(1).tolist()]
            assert within and all(performs[t] == {task} for t in within), (task, [(t, performs[t]) for t in within])


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_phase_weight_prefers_the_window_at_the_robot_samples_progress(backend):
    # One clip of 5 frames that all look alike: language and vision tie every window.
    inputs = corpus(texts=[e(0, D_TEXT)], episodes=[(0, [e(9)] * 5)])
    steps = [e(9)] * 2
    tied = HumanWindowIndex(**inputs, window=2, backend=backend, vis_sum_normalize=True)
    assert tied.search(*query(steps), k=1).frame_indices.tolist() == [[0]]  # the tie's order
    index = HumanWindowIndex(**inputs, window=2, backend=backend, vis_sum_normalize=True, phase_weight=0.5)
    for progress, frame in ((0.0, 0), (0.3, 1), (0.75, 3), (1.0, 4)):
        result = index.search(*query(steps), k=1, query_progress=torch.tensor([progress]))
        assert result.frame_indices.tolist() == [[frame]], progress
        torch.testing.assert_close(result.phase, torch.tensor([[0.5 * (1 - abs(progress - frame / 4))]]))
        torch.testing.assert_close(result.scores, result.language + result.visual + result.phase)
    with pytest.raises(ValueError, match="pass query_progress"):
        index.search(*query(steps), k=1)
    with pytest.raises(ValueError, match=r"query_progress must be \(B,\)"):
        index.search(*query(steps), k=1, query_progress=torch.tensor([1.5]))


def test_a_phase_weighted_search_over_all_units_equals_the_reference_score():
    inputs = random_corpus(seed=13)
    queries = random_queries(seed=14, batch=5, window=3)
    progress = torch.rand(5, generator=torch.Generator().manual_seed(15))
    index = HumanWindowIndex(**inputs, window=3, shortlist=10**6, backend="exact", vis_sum_normalize=True, phase_weight=0.7)
    result = index.search(*queries, k=4, query_progress=progress)
    episode = inputs["frame_episode"]
    lengths = torch.bincount(episode)
    step = torch.tensor([int((episode[: i + 1] == episode[i]).sum()) - 1 for i in range(len(episode))])
    clip_progress = step / (lengths[episode] - 1).clamp(min=1)
    everything = torch.ones(len(episode), dtype=torch.bool)
    expected = reference_scores(inputs, everything, *queries, True) + 0.7 * (1 - (progress[:, None] - clip_progress[None]).abs())
    top = expected.topk(4, dim=1)
    assert result.frame_indices.tolist() == top.indices.tolist()
    torch.testing.assert_close(result.scores, top.values)


# ---------------------------------------------------------------------- random corpora
def random_corpus(seed: int, texts: int = 40, episodes: int = 80, clusters: int = 0) -> dict:
    """Episodes of 1-11 frames; with ``clusters``, texts lie around that many centres."""
    g = torch.Generator().manual_seed(seed)
    if clusters:
        centres = F.normalize(torch.randn(clusters, D_TEXT, generator=g), dim=-1)
        noise = 0.05 * torch.randn(texts, D_TEXT, generator=g)
        text_embeddings = centres.repeat_interleave(texts // clusters, 0) + noise
    else:
        text_embeddings = torch.randn(texts, D_TEXT, generator=g)
    lengths = torch.randint(1, 12, (episodes,), generator=g)
    episode_text = torch.randint(0, texts, (episodes,), generator=g)
    frame_episode = torch.arange(episodes).repeat_interleave(lengths)
    return {
        "text_embeddings": F.normalize(text_embeddings, dim=-1),
        "frame_text": episode_text[frame_episode],
        "frame_visual": F.normalize(torch.randn(len(frame_episode), D_VISUAL, generator=g), dim=-1),
        "frame_episode": frame_episode,
    }


def random_queries(seed: int, batch: int, window: int, text_embeddings: torch.Tensor | None = None):
    """Robot samples with 0..T-1 padded first steps; texts near corpus texts when given."""
    g = torch.Generator().manual_seed(seed)
    if text_embeddings is None:
        text = torch.randn(batch, D_TEXT, generator=g)
    else:
        text = text_embeddings[torch.randint(0, len(text_embeddings), (batch,), generator=g)]
        text = text + 0.05 * torch.randn(batch, D_TEXT, generator=g)
    visual = torch.randn(batch, window, D_VISUAL, generator=g)
    padded = torch.randint(0, window, (batch,), generator=g)
    valid = torch.arange(window)[None] >= padded[:, None]
    return F.normalize(text, dim=-1), F.normalize(visual, dim=-1), valid


def reference_scores(inputs: dict, valid_units, text, visual, valid, normalize: bool) -> torch.Tensor:
    """(B, N) the full score of every window, one frame and one step at a time; -inf if not a unit."""
    episode, frames = inputs["frame_episode"], inputs["frame_visual"]
    window = visual.shape[1]
    scores = torch.full((len(text), len(frames)), -math.inf)
    for b in range(len(text)):
        for i in range(len(frames)):
            if not valid_units[i]:
                continue
            pairs = [
                float(frames[i - s] @ visual[b, window - 1 - s])
                for s in range(window)
                if i - s >= 0 and episode[i - s] == episode[i] and valid[b, window - 1 - s]
            ]
            visual_part = sum(pairs) / max(len(pairs), 1) if normalize else sum(pairs)
            scores[b, i] = float(inputs["text_embeddings"][inputs["frame_text"][i]] @ text[b]) + visual_part
    return scores


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("normalize", [False, True])
def test_search_over_all_units_equals_the_reference_score(backend, normalize):
    inputs = random_corpus(seed=1)
    valid_units = torch.rand(len(inputs["frame_text"]), generator=torch.Generator().manual_seed(2)) > 0.3
    queries = random_queries(seed=3, batch=4, window=3)
    # faiss probes one list of four at first: the search must widen until it has every unit.
    index = HumanWindowIndex(
        **inputs, window=3, shortlist=10**6, backend=backend, vis_sum_normalize=normalize,
        valid_units=valid_units, nlist=4, nprobe=1,
    )  # fmt: skip
    result = index.search(*queries, k=5)
    expected = reference_scores(inputs, valid_units, *queries, normalize).topk(5, dim=1)
    assert result.frame_indices.tolist() == expected.indices.tolist()
    torch.testing.assert_close(result.scores, expected.values)
    torch.testing.assert_close(result.scores, result.language + result.visual)


def test_faiss_agrees_with_exact_on_a_clustered_corpus():
    inputs = random_corpus(seed=4, texts=320, episodes=600, clusters=8)
    queries = random_queries(seed=5, batch=16, window=4, text_embeddings=inputs["text_embeddings"])
    exact = HumanWindowIndex(**inputs, window=4, shortlist=60, backend="exact")
    approx = HumanWindowIndex(**inputs, window=4, shortlist=60, backend="faiss", nlist=8, nprobe=2)
    assert approx.build_settings == {"backend": "faiss", "nlist": 8}
    for k in (2, 4):
        assert measure_recall(approx, exact, queries, k) == 1.0


def test_measure_recall_counts_the_missed_reference_windows():
    inputs = random_corpus(seed=6)
    queries = random_queries(seed=7, batch=8, window=3)
    full = HumanWindowIndex(**inputs, window=3, shortlist=10**6, backend="exact")
    narrow = HumanWindowIndex(**inputs, window=3, shortlist=1, backend="exact")  # one text per query
    truth = full.search(*queries, k=4).frame_indices
    found = narrow.search(*queries, k=4).frame_indices
    hits = sum(len(set(f) & set(t)) for f, t in zip(found.tolist(), truth.tolist(), strict=True))
    assert measure_recall(narrow, full, queries, k=4) == pytest.approx(hits / truth.numel())
    assert measure_recall(full, full, queries, k=4) == 1.0


# ---------------------------------------------------------------------- backend choice
def test_auto_backend_uses_faiss_from_the_threshold_on(monkeypatch):
    inputs = random_corpus(seed=8)  # 40 texts
    monkeypatch.setattr(search_module, "FAISS_MIN_TEXTS", 41)
    assert HumanWindowIndex(**inputs, window=3).backend == "exact"
    monkeypatch.setattr(search_module, "FAISS_MIN_TEXTS", 40)
    assert HumanWindowIndex(**inputs, window=3).backend == "faiss"


def test_auto_backend_without_faiss_warns_and_searches_exactly(monkeypatch, caplog):
    inputs = random_corpus(seed=8)
    monkeypatch.setattr(search_module, "FAISS_MIN_TEXTS", 40)
    monkeypatch.setitem(sys.modules, "faiss", None)  # `import faiss` now raises ImportError
    with caplog.at_level(logging.WARNING, logger=search_module.__name__):
        index = HumanWindowIndex(**inputs, window=3)
    assert index.backend == "exact"
    assert "faiss-cpu is not installed" in caplog.text and "lerobot_policy_arvrm[retrieval]" in caplog.text


def test_faiss_backend_without_faiss_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "faiss", None)
    with pytest.raises(ImportError, match=r"lerobot_policy_arvrm\[retrieval\]"):
        HumanWindowIndex(**random_corpus(seed=8), window=3, backend="faiss")


class KilledBuild(Exception):
    pass


def test_a_faiss_build_killed_in_its_k_means_resumes_it_and_builds_the_uninterrupted_index(tmp_path, monkeypatch):
    inputs = random_corpus(seed=15, texts=400, episodes=700, clusters=10)
    queries = random_queries(seed=16, batch=8, window=4, text_embeddings=inputs["text_embeddings"])
    settings = dict(window=4, shortlist=40, backend="faiss", nlist=10, nprobe=3)
    uninterrupted = HumanWindowIndex(**inputs, **settings)
    expected = uninterrupted.search(*queries, k=3)

    iteration = text_index_module._kmeans_iteration
    calls, killed = [], []

    def killed_at_the_fourth(*args):
        calls.append(1)
        if len(calls) == 4 and not killed:
            killed.append(1)
            raise KilledBuild
        return iteration(*args)

    monkeypatch.setattr(text_index_module, "_kmeans_iteration", killed_at_the_fourth)
    with pytest.raises(KilledBuild):
        HumanWindowIndex.load_or_build(tmp_path / "index", **inputs, **settings)
    assert (tmp_path / ".index.build" / text_index_module.KMEANS_FILE).is_file()
    calls.clear()
    resumed = HumanWindowIndex.load_or_build(tmp_path / "index", **inputs, **settings)
    assert len(calls) == text_index_module.KMEANS_ITERATIONS - 3  # the three saved iterations are not run again
    assert not (tmp_path / ".index.build").exists()  # deleted once the index is saved
    centroids = [t._texts.index.quantizer.reconstruct_n(0, 10) for t in (resumed, uninterrupted)]
    assert (centroids[0] == centroids[1]).all()
    for got, want in zip(resumed.search(*queries, k=3), expected, strict=True):
        assert torch.equal(got, want)


def test_k_means_one_iteration_at_a_time_gives_faiss_own_ivf_training():
    """So an index built resumably is the IVF-Flat that faiss's ``train`` gives (and the committed
    recall measurements stand)."""
    import faiss

    g = torch.Generator().manual_seed(18)
    sample = F.normalize(torch.randn(2000, D_TEXT, generator=g), dim=-1).numpy()
    reference = faiss.IndexIVFFlat(faiss.IndexFlatIP(D_TEXT), D_TEXT, 40, faiss.METRIC_INNER_PRODUCT)
    reference.train(sample)
    assert reference.cp.niter == text_index_module.KMEANS_ITERATIONS
    got = text_index_module.train_centroids(sample, nlist=40, progress=False)
    assert (got == reference.quantizer.reconstruct_n(0, 40)).all()


def test_k_means_saved_for_another_sample_is_not_resumed(tmp_path, monkeypatch):
    g = torch.Generator().manual_seed(17)
    sample, other = (F.normalize(torch.randn(200, D_TEXT, generator=g), dim=-1).numpy() for _ in range(2))
    text_index_module.train_centroids(other, nlist=5, work_dir=tmp_path, progress=False)
    iteration = text_index_module._kmeans_iteration
    calls = []
    monkeypatch.setattr(text_index_module, "_kmeans_iteration", lambda *a: calls.append(1) or iteration(*a))
    got = text_index_module.train_centroids(sample, nlist=5, work_dir=tmp_path, progress=False)
    assert len(calls) == text_index_module.KMEANS_ITERATIONS
    assert (got == text_index_module.train_centroids(sample, nlist=5, progress=False)).all()


# ---------------------------------------------------------------------- save / load
@pytest.mark.parametrize("backend", BACKENDS)
def test_saved_index_loads_and_searches_the_same(tmp_path, backend, monkeypatch):
    inputs = random_corpus(seed=9, texts=80, episodes=150, clusters=4)
    queries = random_queries(seed=10, batch=6, window=4, text_embeddings=inputs["text_embeddings"])
    settings = dict(window=4, shortlist=30, backend=backend)
    built = HumanWindowIndex.load_or_build(tmp_path / "index", **inputs, **settings, nlist=4)
    expected = built.search(*queries, k=3)

    monkeypatch.setattr(FaissTexts, "build", None)  # a second build would fail: it must load
    loaded = HumanWindowIndex.load_or_build(tmp_path / "index", **inputs, **settings)
    assert loaded.backend == backend and loaded.query_settings == built.query_settings
    for got, want in zip(loaded.search(*queries, k=3), expected, strict=True):
        assert torch.equal(got, want)
    wider = HumanWindowIndex.load(tmp_path / "index", **inputs, shortlist=10**6)
    assert wider.shortlist == 10**6 and wider.window == 4


@pytest.mark.parametrize(
    "change, field",
    [
        (lambda inputs: inputs["frame_text"].__setitem__(0, (inputs["frame_text"][0] + 1) % 40), "frame_text"),
        (lambda inputs: inputs["text_embeddings"].__setitem__(0, -inputs["text_embeddings"][0]), "text_embeddings"),
        (lambda inputs: inputs.update(frame_visual=inputs["frame_visual"][:, :8]), "frame_visual"),
        (lambda inputs: inputs.update(valid_units=torch.arange(len(inputs["frame_text"])) > 0), "valid_units"),
    ],
)
def test_load_refuses_an_index_built_from_other_inputs(tmp_path, change, field):
    inputs = random_corpus(seed=11)
    HumanWindowIndex(**inputs, window=3, backend="exact").save(tmp_path / "index")
    change(inputs)
    with pytest.raises(IndexMismatchError, match=field):
        HumanWindowIndex.load(tmp_path / "index", **inputs)


def test_load_or_build_refuses_an_index_built_with_another_backend(tmp_path):
    inputs = random_corpus(seed=12)
    HumanWindowIndex(**inputs, window=3, backend="exact").save(tmp_path / "index")
    with pytest.raises(IndexMismatchError, match="backend"):
        HumanWindowIndex.load_or_build(tmp_path / "index", **inputs, window=3, backend="faiss")


def test_save_never_replaces_a_directory_that_is_not_an_index(tmp_path):
    (tmp_path / "dataset").mkdir()
    (tmp_path / "dataset" / "data.parquet").write_text("keep me")
    with pytest.raises(FileExistsError, match="holds no saved HumanWindowIndex"):
        HumanWindowIndex(**random_corpus(seed=13), window=3).save(tmp_path / "dataset")
    assert (tmp_path / "dataset" / "data.parquet").read_text() == "keep me"


def test_save_after_a_killed_save_leaves_only_the_index(tmp_path):
    inputs = random_corpus(seed=13)
    torn = tmp_path / ".index.tmp12345"  # what a save killed before its rename leaves
    torn.mkdir()
    (torn / "units_by_text.npy").write_bytes(b"torn")
    HumanWindowIndex(**inputs, window=3).save(tmp_path / "index")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["index"]
    assert HumanWindowIndex.load(tmp_path / "index", **inputs).num_units == len(inputs["frame_text"])


def test_load_of_a_directory_without_an_index_says_how_to_make_one(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"index\.json.*save"):
        HumanWindowIndex.load(tmp_path, **random_corpus(seed=13))


# ---------------------------------------------------------------------- bad input
def test_bad_inputs_name_the_field():
    inputs = random_corpus(seed=14)
    shuffled = dict(inputs, frame_episode=inputs["frame_episode"].flip(0).roll(3))
    with pytest.raises(ValueError, match="frame_episode.*not contiguous"):
        HumanWindowIndex(**shuffled, window=3)
    with pytest.raises(ValueError, match=r"frame_text\[0\].*text_embeddings"):
        HumanWindowIndex(**dict(inputs, frame_text=inputs["frame_text"] + 100), window=3)
    index = HumanWindowIndex(**inputs, window=3)
    text, visual, valid = random_queries(seed=15, batch=2, window=3)
    with pytest.raises(ValueError, match="query_visual"):
        index.search(text, visual[:, :2], valid, k=1)
    with pytest.raises(ValueError, match="k must be"):
        index.search(text, visual, valid, k=index.num_units + 1)


@pytest.mark.parametrize("scan", ["bf16", "int8"])
@pytest.mark.parametrize("normalize", [False, True])
def test_a_reduced_precision_text_scan_returns_the_fp32_scan_results_among_near_ties(monkeypatch, normalize, scan):
    """Texts closer than bf16 or int8 resolve: the scan's ceiling must widen it until its
    shortlist is the fp32 one, so every result equals the fp32 scan's."""
    inputs = random_corpus(seed=6, texts=400, episodes=900, clusters=4)
    centres = F.normalize(inputs["text_embeddings"][::100], dim=-1)
    # Four clusters of texts a few 1e-4 apart: their bf16 and int8 scores tie or swap.
    g = torch.Generator().manual_seed(7)
    inputs["text_embeddings"] = F.normalize(centres.repeat_interleave(100, 0) + 3e-4 * torch.randn(400, D_TEXT, generator=g), dim=-1)
    queries = random_queries(seed=8, batch=12, window=4, text_embeddings=inputs["text_embeddings"])
    settings = dict(window=4, shortlist=40, backend="exact", vis_sum_normalize=normalize)
    scans = {}
    for name in ("fp32", scan):
        index = HumanWindowIndex(**inputs, **settings)
        index._texts = ExactTexts(index.text_embeddings, index.text_unit_offsets.diff() > 0, scan=name)
        scans[name] = index
    calls = []
    candidates = scans[scan]._texts.candidates
    monkeypatch.setattr(scans[scan]._texts, "candidates", lambda q, k, n: calls.append(len(q)) or candidates(q, k, n))
    fp32, reduced = scans["fp32"].search(*queries, k=6), scans[scan].search(*queries, k=6)
    assert len(calls) > 1  # some queries fell within the scan's error and were scanned again
    assert torch.equal(fp32.frame_indices, reduced.frame_indices)
    assert torch.equal(fp32.paired_steps, reduced.paired_steps)
    for name in ("scores", "language", "visual"):  # fp32 both, rounded in another order
        torch.testing.assert_close(getattr(fp32, name), getattr(reduced, name), rtol=0, atol=1e-6)


@pytest.mark.parametrize("dim", [1, 64, 384, 1024])
def test_the_int8_scans_ceiling_bounds_its_error_on_this_machines_kernel(dim):
    """The int8 scan's error bound is a proof about fbgemm's arithmetic (the query grid it must
    leave unchanged, no int16 saturation): it must hold on the kernel this machine runs, for
    random queries, queries that are texts, and queries whose entries all sit at the extremes."""
    g = torch.Generator().manual_seed(dim)
    texts = F.normalize(torch.randn(3000, dim, generator=g), dim=1)
    texts[:1000] = F.normalize(texts[:1] + 0.05 * torch.randn(1000, dim, generator=g), dim=1)  # a tight cluster
    texts[1000] = F.normalize(torch.ones(dim), dim=0)  # every entry at the row's maximum
    scan = ExactTexts(texts, torch.ones(len(texts), dtype=torch.bool), scan="int8")
    signs = torch.where(torch.rand(8, dim, generator=g) < 0.5, -1.0, 1.0)
    batches = [torch.randn(8, dim, generator=g), texts[torch.randint(0, 3000, (8,), generator=g)], signs, signs.abs()]
    for queries in batches:
        queries = F.normalize(queries, dim=1)
        scores, bound = scan._int8_scores(queries)
        error = (scores.double() - queries.double() @ texts.double().T).abs().amax(1)
        assert (error <= bound.double()).all(), (error, bound)
        assert (bound < 0.05).all()  # a bound this loose would make every search widen


def test_the_exact_scan_is_bf16_where_bf16_is_fast_else_int8_on_x86s_int8_kernels(monkeypatch):
    inputs = random_corpus(seed=9)
    for has_bf16, engine, expected in ((True, "x86", "bf16"), (False, "x86", "int8"), (False, "fbgemm", "int8"),
                                       (False, "qnnpack", "fp32")):  # fmt: skip
        monkeypatch.setattr(text_index_module, "bf16_is_fast", lambda device, has=has_bf16: has)
        monkeypatch.setattr(torch.backends.quantized, "engine", engine, raising=False)
        index = HumanWindowIndex(**inputs, window=3, backend="exact")
        assert index._texts.scan == expected
        if expected != "int8":  # int8 holds no fp32 or bf16 copy of the texts
            assert index._texts.matrix.dtype == (torch.bfloat16 if expected == "bf16" else torch.float32)


@pytest.mark.filterwarnings("error")
def test_an_index_with_an_int8_scan_pickles_quietly_and_searches_alike_after(tmp_path):
    """A DataLoader worker started by spawn receives the index pickled. fbgemm's packed int8
    matrix is left out (pickling it warns, and it is 200 MB at 505k texts) and rebuilt there:
    the copy must search as the original does."""
    import pickle

    inputs = random_corpus(seed=13)
    queries = random_queries(seed=14, batch=4, window=3, text_embeddings=inputs["text_embeddings"])
    index = HumanWindowIndex(**inputs, window=3, backend="exact")
    index._texts = ExactTexts(index.text_embeddings, index.text_unit_offsets.diff() > 0, scan="int8")
    before = index.search(*queries, k=2)
    copy = pickle.loads(pickle.dumps(index))
    index.shortlist_cache = copy.shortlist_cache = ShortlistCache(0)
    assert torch.equal(copy.search(*queries, k=2).frame_indices, before.frame_indices)


# ---------------------------------------------------------------------- stage 1's cache
def task_batches(inputs: dict, tasks: int, batches: int, batch: int, window: int, seed: int):
    """Robot batches whose instructions repeat, as a robot dataset's do: ``tasks`` texts, new windows each batch."""
    instructions = random_queries(seed, tasks, window, inputs["text_embeddings"])[0]
    g = torch.Generator().manual_seed(seed + 1)
    for b in range(batches):
        text = instructions[torch.randint(0, tasks, (batch,), generator=g)]
        _, visual, valid = random_queries(seed + 2 + b, batch, window)
        yield text, visual, valid


@pytest.mark.parametrize("backend", ["fp32", "bf16", "int8", "faiss"])
@pytest.mark.parametrize("margin", [None, 0.05])
def test_the_shortlist_cache_returns_what_an_uncached_search_returns(backend, margin, monkeypatch):
    monkeypatch.setattr(text_index_module, "bf16_is_fast", lambda device: backend == "bf16")
    inputs = random_corpus(seed=21, texts=160, episodes=300, clusters=4)
    settings = dict(window=4, shortlist=25, backend="faiss" if backend == "faiss" else "exact", nlist=4, nprobe=1,
                    language_margin=margin)  # fmt: skip
    cached = HumanWindowIndex(**inputs, **settings)
    uncached = HumanWindowIndex(**inputs, **settings, shortlist_cache=0)
    for queries in task_batches(inputs, tasks=3, batches=4, batch=6, window=4, seed=22):
        for got, want in zip(cached.search(*queries, k=3), uncached.search(*queries, k=3), strict=True):
            assert torch.equal(got, want)
    assert len(cached.shortlist_cache) == 3 and len(uncached.shortlist_cache) == 0


def test_a_cached_instruction_is_not_searched_again_and_a_new_one_is(monkeypatch):
    inputs = random_corpus(seed=23, texts=80, episodes=150)
    index = HumanWindowIndex(**inputs, window=3, shortlist=20, backend="exact")
    seen, unseen = (next(task_batches(inputs, tasks=2, batches=1, batch=5, window=3, seed=s)) for s in (24, 25))
    index.search(*seen, k=2)
    searched = []
    original = index._texts.candidates
    monkeypatch.setattr(index._texts, "candidates", lambda q, *a: searched.append(len(q)) or original(q, *a))
    index.search(*seen, k=2)
    assert searched == []  # every instruction of the batch was cached
    index.search(*unseen, k=2)
    assert searched and searched[0] == len(torch.unique(unseen[0], dim=0))  # each new instruction once


def test_the_shortlist_cache_keeps_at_most_its_capacity_and_the_latest_texts(monkeypatch):
    inputs = random_corpus(seed=26, texts=80, episodes=150)
    index = HumanWindowIndex(**inputs, window=3, shortlist=20, backend="exact", shortlist_cache=2)
    text, visual, valid = random_queries(seed=27, batch=5, window=3, text_embeddings=inputs["text_embeddings"])
    for i in range(5):
        index.search(text[i : i + 1], visual[i : i + 1], valid[i : i + 1], k=2)
    assert len(index.shortlist_cache) == 2
    searched = []
    original = index._texts.candidates
    monkeypatch.setattr(index._texts, "candidates", lambda q, *a: searched.append(len(q)) or original(q, *a))
    index.search(text[3:5], visual[3:5], valid[3:5], k=2)
    assert searched == []  # the last two texts are kept
    index.search(text[:1], visual[:1], valid[:1], k=2)
    assert searched == [1]  # the first was dropped


@pytest.mark.parametrize("change", [{"nprobe": 4}, {"language_margin": 0.0}, {"shortlist": 200}])
def test_a_changed_setting_is_not_answered_from_the_cache(change):
    inputs = random_corpus(seed=28, texts=160, episodes=300)
    settings = dict(window=4, shortlist=25, backend="faiss", nlist=4, nprobe=1)
    index = HumanWindowIndex(**inputs, **settings)
    queries = random_queries(seed=29, batch=6, window=4, text_embeddings=inputs["text_embeddings"])
    before = index.search(*queries, k=3)
    for name, value in change.items():
        setattr(index, name, value)
    fresh = HumanWindowIndex(**inputs, **{**settings, **change}, shortlist_cache=0)
    after, want = index.search(*queries, k=3), fresh.search(*queries, k=3)
    assert all(torch.equal(g, w) for g, w in zip(after, want, strict=True))
    assert not all(torch.equal(g, w) for g, w in zip(before, want, strict=True))  # the change mattered here


@pytest.mark.parametrize("backend", ["fp32", "bf16", "int8", "faiss"])
def test_a_shortlist_cached_from_a_batch_of_one_equals_an_uncached_batch_search(backend, monkeypatch):
    # At a real text width (MiniLM's 384) a batched matmul rounds a row's scores with the batch's
    # shape; the cache then kept the rounding of whichever batch first saw the instruction.
    monkeypatch.setattr(text_index_module, "bf16_is_fast", lambda device: backend == "bf16")
    g = torch.Generator().manual_seed(30)
    texts, d_text, window = 500, 384, 4
    frame_episode = torch.arange(1000).repeat_interleave(5)
    inputs = {
        "text_embeddings": F.normalize(torch.randn(texts, d_text, generator=g), dim=-1),
        "frame_text": torch.randint(0, texts, (1000,), generator=g)[frame_episode],
        "frame_visual": F.normalize(torch.randn(len(frame_episode), D_VISUAL, generator=g), dim=-1),
        "frame_episode": frame_episode,
    }
    text = F.normalize(torch.randn(8, d_text, generator=g), dim=-1)
    visual, valid = torch.randn(8, window, D_VISUAL, generator=g), torch.ones(8, window, dtype=torch.bool)
    settings = dict(window=window, shortlist=100, backend="faiss" if backend == "faiss" else "exact", progress=False)
    cached, uncached = HumanWindowIndex(**inputs, **settings), HumanWindowIndex(**inputs, **settings, shortlist_cache=0)
    for i in range(8):  # each instruction seen alone first
        cached.search(text[i : i + 1], visual[i : i + 1], valid[i : i + 1], k=2)
    both = cached.search(text, visual, valid, k=2), uncached.search(text, visual, valid, k=2)
    for got, want in zip(*both, strict=True):
        assert torch.equal(got, want)


def test_a_loaded_index_can_be_changed_in_memory_without_touching_its_files(tmp_path):
    # Its arrays are memory-mapped: a write into a read-only map kills the process (so: a subprocess).
    inputs = random_corpus(seed=31)
    HumanWindowIndex(**inputs, window=3, backend="exact").save(tmp_path / "index")
    torch.save(inputs, tmp_path / "inputs.pt")
    script = f"""
import numpy as np, torch
from lerobot_arvrm.retrieval import HumanWindowIndex
index = HumanWindowIndex.load({str(tmp_path / 'index')!r}, **torch.load({str(tmp_path / 'inputs.pt')!r}))
before = np.load({str(tmp_path / 'index' / 'units_by_text.npy')!r}).copy()
index.units_by_text[0] = index.units_by_text[0] + 1
assert np.array_equal(np.load({str(tmp_path / 'index' / 'units_by_text.npy')!r}), before)
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
