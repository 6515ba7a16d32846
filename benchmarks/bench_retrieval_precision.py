"""Does retrieval find human clips of the robot's task? Precision of the top-J windows, by score.

The generated human corpus (``arvrm-make-human-corpus``) knows the task of every video, so each
retrieved human window has a task label; a robot window's task is its Meta-World task. Precision
is the share of the top-J windows (J = 2, the default ``num_retrieved``) whose video task is the
robot sample's task; ``any`` is the share of robot samples with at least one such window. The
corpus also records what each narrated action performs (``human.corpus.corpus_actions``), so a
window is also scored on the action its last frame shows: *action precision* counts the windows
ending on the robot task's own action (drawer-open: a drawer being opened, from a drawer-open or a
drawer-close video), *other action* those ending on another action of the same scene (closing).

Every robot window (T = 10 steps ``stride`` frames apart, ending at every frame of the robot
dataset) is scored against every retrievable human window (its last frame has a hand; windows
are aligned at their ends and the visual term runs over the steps valid in both), exactly, with
the frozen features of the feature store. Scores compared (language = cosine of the instruction
embeddings; c_t = per-step visual cosine over the n paired steps):

* ``paper``: language + sum_t c_t (the paper's formula), over the language shortlist of S windows;
* ``mean``: language + mean_t c_t;
* ``language``: language alone; ``visual sum`` / ``visual mean``: vision alone;
* each with the shortlist of the whole corpus and of a tenth of it (what the demo passes);
* ``policy's retrieval``: what stage 2 runs, ``HumanWindowIndex`` with the policy's settings
  (the mean, whole texts until a tenth of the corpus) with its default ``language_margin`` and
  without one.

With ``--backends``, the policy's retrieval (its default margin, robot stride 1) is also run with
each text-search backend that ``bench_retrieval.py`` times on synthetic corpora: exact search with
stage 1's scan in fp32 (the reference), exact search with the scan this machine runs (int8 or
bf16), and faiss IVF-Flat with ``--nlist`` lists at each ``--nprobes`` (forced: below ``FAISS_MIN_TEXTS`` the policy would
search exactly). Each row gives its recall@J against the fp32 reference beside its precision. On a
generated corpus the texts are few (narrations) and stage 1 runs once per robot instruction, so
this checks that the backends find the same windows on real features; it does not measure them at
the synthetic benchmark's scale.

A second table measures how much a window's steps differ in time, robot against human: the share
of the variance of the robot actions (and of the human keypoints) that lies *within* windows
rather than between them. A share near 0 means the T steps of a window are nearly the same, so
pairing robot step t with human step t matches a constant robot target with a moving hand.

    .venv/bin/python benchmarks/bench_retrieval_precision.py --human-root outputs/demo/human \\
        --corpus outputs/demo/human_corpus --robot-root outputs/demo/robot

Writes ``benchmarks/results/retrieval_precision.{md,json}``.
"""

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

RESULTS = Path(__file__).parent / "results"


def encoders():
    from lerobot_arvrm.configuration_arvrm import ARVRMConfig
    from lerobot_arvrm.model.encoders import FrozenImageEncoder, FrozenTextEncoder
    from lerobot_arvrm.pipeline import SMALL_CPU_CONFIG

    fields = json.loads(SMALL_CPU_CONFIG.read_text())["policy"]
    cfg = ARVRMConfig(**{k: v for k, v in fields.items() if k != "type"})
    return cfg, FrozenTextEncoder(cfg.text_encoder), FrozenImageEncoder(cfg.image_encoder, cfg.image_encoder_size)


def human_side(human_root: Path, corpus: Path, repo_id: str, cfg, text_encoder, image_encoder):
    """The feature store and, per stored human frame, the task of its video, the action on screen
    (``performs``, "" between actions) and how far through that action the hand is: oracle
    retrieval's labels (``retrieval.oracle.OracleRetrieval``)."""
    from lerobot_arvrm.retrieval.oracle import HUMAN_SIDECAR, OracleRetrieval
    from lerobot_arvrm.retrieval.store import HumanFeatureStore

    store = HumanFeatureStore.build_or_load(
        repo_id, human_root, text_encoder, image_encoder, image_encoder_spec=cfg.image_encoder,
        text_encoder_spec=cfg.text_encoder,
    )  # fmt: skip
    truth = OracleRetrieval(store, human_root, corpus, np.ones(len(store.episode), dtype=bool))
    sidecar = json.loads((human_root / HUMAN_SIDECAR).read_text())
    video_task = {v["video_uid"]: v["arvrm_corpus"]["task"] for v in json.loads((corpus / "ego4d.json").read_text())["videos"]}
    episode_task = {e["episode_index"]: video_task[Path(e["video"]).stem] for e in sidecar["episodes"]}
    task = np.array([episode_task[int(e)] for e in store.episode[:, 0]])
    return store, task, truth.performs.astype(str), truth.progress


def episode_labels(robot_root: Path) -> dict[int, tuple[str, str, str]]:
    """Per robot episode: (its task as the report names it, the corpus task whose videos show it,
    the corpus action that does it), from the collector's info file.

    ``arvrm-collect-metaworld``'s Meta-World tasks are the corpus's names for both. A LIBERO task
    (``arvrm-collect-libero``; needs LIBERO, so run this in ``.venv-libero``) is read from its BDDL
    goal: ``human.corpus.libero_corpus_task`` names the videos, ``libero_motion`` the action.
    """
    meta = robot_root / "meta"
    if (meta / "arvrm_collect.json").is_file():
        episodes = json.loads((meta / "arvrm_collect.json").read_text())["episodes"]
        return {int(e["episode_index"]): (e["task"].removesuffix("-v3"),) * 3 for e in episodes}
    info_path = meta / "arvrm_collect_libero.json"
    if not info_path.is_file():
        raise SystemExit(f"{robot_root}: neither {meta / 'arvrm_collect.json'} nor {info_path}; make the robot dataset "
                         "with arvrm-collect-metaworld or arvrm-collect-libero, which record each episode's task")  # fmt: skip
    from libero.libero import benchmark

    from lerobot_arvrm.envs.libero_expert import goal_steps_of_bddl
    from lerobot_arvrm.human.corpus.scenes import libero_corpus_task, libero_motion

    info = json.loads(info_path.read_text())
    # (a collection of one suite before format 2 names it only in its fingerprint)
    episodes = [{"suite": info["fingerprint"]["suite"], **e} for e in info["episodes"]]
    labels = {}
    for suite_name, task_id in {(e["suite"], int(e["task_id"])) for e in episodes}:
        suite = benchmark.get_benchmark_dict()[suite_name]()
        steps = goal_steps_of_bddl(suite.get_task_bddl_file_path(task_id))
        scene, motions = libero_corpus_task(steps), {libero_motion(target) for _, target in steps}
        if scene is None or len(motions) != 1:
            raise SystemExit(f"{info_path}: {suite_name} task {task_id} ({suite.get_task(task_id).language!r}) has no corpus "
                             "task of its motions (human.corpus.libero_corpus_task); collect the tasks the corpus shows")  # fmt: skip
        labels[suite_name, task_id] = (f"{suite_name} {task_id}", scene, motions.pop())
    return {int(e["episode_index"]): labels[e["suite"], int(e["task_id"])] for e in episodes}


def robot_side(robot_root: Path, repo_id: str, text_encoder, image_encoder):
    """Per robot frame: camera-0 CLS (N, D), episode index, the labels of ``episode_labels`` (task,
    corpus task, corpus action: three arrays), instruction embedding, and its progress through its
    episode (frame / the first success the sidecar records, at most 1: what the policy's
    phase-weighted and oracle retrieval use)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    from lerobot_arvrm.modeling_arvrm import _episode_spans

    dataset = LeRobotDataset(repo_id, root=robot_root)
    camera = dataset.meta.camera_keys[0]
    cls, episode, index, task_text = [], [], [], []
    for lo in tqdm(range(0, len(dataset), 64), desc="robot frames"):
        items = [dataset[i] for i in range(lo, min(len(dataset), lo + 64))]
        cls.append(image_encoder(torch.stack([it[camera] for it in items]).float())[0])
        episode += [int(it["episode_index"]) for it in items]
        index += [int(it["index"]) for it in items]
        task_text += [it["task"] for it in items]
    labels = episode_labels(robot_root)
    spans = _episode_spans(dataset.meta)  # what the policy places its samples by
    progress = np.array([min(1.0, (i - spans[e][0]) / max(spans[e][1], 1)) for i, e in zip(index, episode, strict=True)])
    texts = sorted(set(task_text))
    lang = F.normalize(text_encoder(texts).float(), dim=-1)
    lang_of = {t: lang[i] for i, t in enumerate(texts)}
    return (
        F.normalize(torch.cat(cls), dim=-1),
        np.array(episode),
        tuple(np.array([labels[e][i] for e in episode]) for i in range(3)),
        torch.stack([lang_of[t] for t in task_text]),
        progress,
    )


def precision_of(top: np.ndarray, robot, human_task, human_action, scene_actions: dict, phase) -> dict:
    """Scene and action precision of the retrieved human frames ``top`` (R, J) (each window's last
    frame), and the phase error: over the windows that end on the robot task's own action, the
    mean |robot progress - the window's progress through that action| (``robot`` = per robot
    frame its (task, corpus task, corpus action) of ``episode_labels``; ``scene_actions`` = the
    actions of each corpus task's videos; ``phase`` = the robot frames' progress, the human
    frames' progress through their action)."""
    robot_task, robot_scene, robot_action = robot
    hit = human_task[top] == robot_scene[:, None]
    same_action = human_action[top] == robot_action[:, None]
    # another action of the robot task's scene (a door video's "door-close" for door-open)
    undoing = np.array([[a != action and a in scene_actions.get(scene, ()) for a in row]
                        for scene, action, row in zip(robot_scene, robot_action, human_action[top], strict=True)])  # fmt: skip
    tasks = sorted(set(robot_task))
    robot_progress, human_progress = phase
    error = np.abs(robot_progress[:, None] - np.minimum(human_progress[top], 1.0))[same_action]
    return {"phase_error": float(error.mean()) if error.size else None, "precision": float(hit.mean()), "any": float(hit.any(1).mean()), "action_precision": float(same_action.mean()),
            "other_action": float(undoing.mean()), "per_task": {task: float(hit[robot_task == task].mean()) for task in tasks},
            "per_task_action": {task: float(same_action[robot_task == task].mean()) for task in tasks},
            "per_task_other_action": {task: float(undoing[robot_task == task].mean()) for task in tasks}}  # fmt: skip


def within_window_share(values: np.ndarray, episode: np.ndarray, t: int, stride: int) -> float:
    """Share of the variance of per-frame ``values`` (N, F) that lies within the windows."""
    steps, valid = window_steps(episode, np.arange(len(values)), t, stride)
    windows = values[steps]  # (N, T, F)
    w = valid[..., None].astype(np.float64)
    mean = (windows * w).sum(1, keepdims=True) / w.sum(1, keepdims=True)
    within = (((windows - mean) ** 2) * w).sum() / w.sum()
    return float(within / values.var(0).sum())


def window_steps(episode: np.ndarray, last: np.ndarray, t: int, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame indices (W, T) of windows ending at ``last`` with steps ``stride`` apart, and validity."""
    steps = last[:, None] - stride * np.arange(t - 1, -1, -1)[None]
    first = np.searchsorted(episode, episode[last], side="left")
    valid = steps >= first[:, None]
    return np.where(valid, steps, last[:, None]), valid


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--human-root", type=Path, required=True)
    parser.add_argument("--human-repo-id", default="local/arvrm_demo_human")
    parser.add_argument("--corpus", type=Path, required=True, help="the arvrm-make-human-corpus root (task labels)")
    parser.add_argument("--robot-root", type=Path, required=True)
    parser.add_argument("--robot-repo-id", default="local/arvrm_demo")
    parser.add_argument("--strides", default="1,4,8", help="robot history strides to compare")
    parser.add_argument("--top", type=int, default=2, help="J")
    parser.add_argument("--phase-weight", type=float, default=1.0, help="retrieval_phase_weight of the phase-aware row")
    parser.add_argument("--backends", action="store_true", help="also run the policy's retrieval with each text-search backend")
    parser.add_argument("--nprobes", type=int, nargs="+", default=[16, 128], help="faiss nprobe values of --backends")
    parser.add_argument("--nlist", type=int, default=None, help="faiss inverted lists of --backends (default: the index's, about sqrt of the texts)")
    parser.add_argument("--name", default="retrieval_precision", help="the report's file names (<name>.json, <name>.md)")
    args = parser.parse_args()
    results = measure(args)
    results["command"] = "python " + " ".join(sys.argv)
    write_report(results, args.name)


def measure(args: argparse.Namespace) -> dict:
    """The precision rows (and the within-window variance) for ``main``'s arguments."""
    from lerobot_arvrm.retrieval.search import HumanWindowIndex

    torch.set_grad_enabled(False)
    cfg, text_encoder, image_encoder = encoders()
    t = cfg.history_length
    store, human_task, human_action, human_progress = human_side(args.human_root, args.corpus, args.human_repo_id, cfg, text_encoder, image_encoder)
    robot_cls, robot_episode, robot, robot_lang, robot_progress = robot_side(args.robot_root, args.robot_repo_id, text_encoder, image_encoder)
    robot_task, robot_scene, robot_action = robot
    phase = (robot_progress, human_progress)

    human_cls = F.normalize(torch.from_numpy(np.asarray(store.cls, dtype=np.float32)), dim=-1)
    human_episode = np.asarray(store.episode[:, 0])
    units = np.flatnonzero(np.asarray(store.present).any(-1))  # retrievable: the last frame has a hand
    h_steps, h_valid = window_steps(human_episode, units, t, 1)
    h_lang = torch.from_numpy(store.text_embeddings[store.text_id[units]]).float()
    unit_task, unit_action = human_task[units], human_action[units]
    # The other actions of a robot task's scene (a door video's "door-close" for door-open).
    scene_actions = {task: set(human_action[human_task == task]) - {""} for task in set(human_task)}
    shortlists = {"whole corpus": len(units), "a tenth": max(args.top, len(units) // 10)}

    results = {"human_windows": len(units), "robot_windows": len(robot_cls), "top": args.top, "history_length": t,
               "tasks": sorted(set(robot_task)), "rows": []}  # fmt: skip
    chance = float(np.mean([np.mean(unit_task == scene) for scene in robot_scene]))
    action_chance = float(np.mean([np.mean(unit_action == action) for action in robot_action]))
    results.update(chance=chance, action_chance=action_chance,
                   windows_showing=({action: int((unit_action == action).sum()) for action in sorted(set(robot_action))}))  # fmt: skip
    for stride in [int(s) for s in args.strides.split(",")]:
        r_steps, r_valid = window_steps(robot_episode, np.arange(len(robot_cls)), t, stride)
        language = robot_lang @ h_lang.T  # (R, U)
        # c[r, u, s]: cosine of robot step s and human step s (aligned at the ends)
        per_step = torch.einsum("rsd,usd->rus", robot_cls[torch.from_numpy(r_steps)], human_cls[torch.from_numpy(h_steps)])
        paired = torch.from_numpy(r_valid)[:, None] & torch.from_numpy(h_valid)[None]
        visual_sum = (per_step * paired).sum(-1)
        visual_mean = visual_sum / paired.sum(-1).clamp(min=1)
        scores = {
            "paper (language + visual sum)": language + visual_sum,
            "language + visual mean": language + visual_mean,
            "language only": language,
            "visual sum only": visual_sum,
            "visual mean only": visual_mean,
        }
        lang_rank = language.argsort(dim=1, descending=True, stable=True)
        for shortlist_name, shortlist in shortlists.items():
            allowed = torch.zeros_like(language, dtype=torch.bool).scatter_(1, lang_rank[:, :shortlist], True)
            for name, score in scores.items():
                if name.startswith("visual") and shortlist_name != "whole corpus":
                    continue  # a language shortlist is not vision alone
                top = units[score.masked_fill(~allowed, -torch.inf).topk(args.top, dim=1).indices.numpy()]
                row = {"stride": stride, "score": name, "shortlist": f"{shortlist_name} ({shortlist})",
                       **precision_of(top, robot, human_task, human_action, scene_actions, phase)}  # fmt: skip
                results["rows"].append(row)
                print(row, flush=True)
        # The policy's own retrieval: HumanWindowIndex with ARVRMConfig's settings and the demo's
        # shortlist, with its default language margin and without one, and with a phase weight.
        settings = dict.fromkeys([(cfg.retrieval_language_margin, cfg.retrieval_phase_weight), (None, cfg.retrieval_phase_weight),
                                  (cfg.retrieval_language_margin, args.phase_weight)])  # fmt: skip
        for margin, phase_weight in settings:
            index = HumanWindowIndex(
                store.text_embeddings, store.text_id, store.cls, human_episode, window=t, shortlist=shortlists["a tenth"],
                vis_sum_normalize=cfg.retrieval_vis_sum_normalize, language_margin=margin, phase_weight=phase_weight,
                valid_units=torch.from_numpy(np.asarray(store.present).any(-1).copy()), progress=False,
            )  # fmt: skip
            found = index.search(robot_lang, robot_cls[torch.from_numpy(r_steps)], torch.from_numpy(r_valid), k=args.top,
                                 query_progress=torch.from_numpy(robot_progress))  # fmt: skip
            row = {"stride": stride, "score": f"policy's retrieval, language margin {margin}, phase weight {phase_weight}",
                   "shortlist": f"whole texts, a tenth ({shortlists['a tenth']})",
                   **precision_of(found.frame_indices.numpy(), robot, human_task, human_action, scene_actions, phase)}  # fmt: skip
            results["rows"].append(row)
            print(row, flush=True)

    if args.backends:
        results["backends"] = backend_rows(args, cfg, store, human_episode, robot_lang, robot_cls, robot_episode,
                                           shortlists["a tenth"], (robot, human_task, human_action, scene_actions, phase))  # fmt: skip

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    actions = np.stack(LeRobotDataset(args.robot_repo_id, root=args.robot_root).hf_dataset["action"]).astype(np.float64)
    keypoints = np.asarray(store.keypoints, dtype=np.float64).reshape(len(store.keypoints), -1)
    results["within_window_variance"] = {
        **{f"robot actions, stride {s}": within_window_share(actions, robot_episode, t, int(s)) for s in args.strides.split(",")},
        "human keypoints (3 fps)": within_window_share(keypoints, human_episode, t, 1),
    }
    return results


def backend_rows(args, cfg, store, human_episode, robot_lang, robot_cls, robot_episode, shortlist, labels) -> list[dict]:
    """The policy's retrieval (default margin, stride 1) with each text-search backend: precision,
    recall@``args.top`` against the fp32 exact scan, and search ms per robot window (all at once,
    after a first search that builds what a scan builds lazily, such as the int8 copy).

    Stage 1 (the text search, where the backends differ) runs once per distinct robot
    instruction, so the rows say how many there are; a faiss row with nprobe >= nlist scans every
    list, which makes it exhaustive (recall 1 by construction)."""
    import time

    from lerobot_arvrm.retrieval import measure_recall
    from lerobot_arvrm.retrieval.search import HumanWindowIndex
    from lerobot_arvrm.retrieval.text_index import ExactTexts, default_scan

    r_steps, r_valid = window_steps(robot_episode, np.arange(len(robot_cls)), cfg.history_length, 1)
    queries = (robot_lang, robot_cls[torch.from_numpy(r_steps)], torch.from_numpy(r_valid))

    def index(backend: str, **kwargs) -> HumanWindowIndex:
        return HumanWindowIndex(
            store.text_embeddings, store.text_id, store.cls, human_episode, window=cfg.history_length, shortlist=shortlist,
            vis_sum_normalize=cfg.retrieval_vis_sum_normalize, language_margin=cfg.retrieval_language_margin,
            valid_units=torch.from_numpy(np.asarray(store.present).any(-1).copy()), progress=False, backend=backend,
            shortlist_cache=0, **kwargs,
        )  # fmt: skip

    reference = index("exact")
    reference._texts = ExactTexts(reference.text_embeddings, reference.text_unit_offsets.diff() > 0, scan="fp32")
    candidates = [("exact, fp32 scan (reference)", reference)]
    candidates.append((f"exact, {default_scan()} scan (this machine's)", index("exact")))  # ExactTexts' default scan
    for nprobe in args.nprobes:
        approx = index("faiss", nprobe=nprobe, nlist=args.nlist)
        candidates.append((f"faiss IVF-Flat, nlist {approx._texts.nlist}, nprobe {nprobe}", approx))
    rows = []
    instructions = len(torch.unique(robot_lang, dim=0))
    for name, candidate in candidates:
        candidate.search(*queries, k=args.top)  # warm-up
        start = time.perf_counter()
        found = candidate.search(*queries, k=args.top)
        ms = 1e3 * (time.perf_counter() - start) / len(robot_cls)
        nlist = candidate._texts.nlist if candidate.backend == "faiss" else None
        row = {"backend": name, "texts": int(candidate.num_texts), "instructions": instructions, "search_ms_per_window": ms,
               "exhaustive": nlist is None or candidate.nprobe >= nlist,
               f"recall@{args.top}": measure_recall(candidate, reference, queries, args.top),
               **precision_of(found.frame_indices.numpy(), *labels)}  # fmt: skip
        rows.append(row)
        print(row, flush=True)
    return rows


def write_report(results: dict, name: str) -> None:
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{name}.json").write_text(json.dumps(results, indent=2))
    tasks, top, t = results["tasks"], results["top"], results["history_length"]
    chance, action_chance = results["chance"], results["action_chance"]
    lines = [
        f"# Retrieval precision: {results['robot_windows']} robot windows of {', '.join(tasks)}",
        "",
        f"Command: `{results['command']}`",
        "",
        f"{results['robot_windows']} robot windows (every frame of the robot dataset), {results['human_windows']} "
        f"retrievable human windows. Scene precision = share of the top-{top} windows from a video of the robot sample's task (chance "
        f"{chance:.3f}); any = share of robot windows with at least one; action precision = share of the top-{top} "
        f"windows that end on the robot task's own action, from the corpus's ground truth (chance {action_chance:.3f}); "
        "other action = share that end on another action of the task's scene (closing for door-open). Per task: action "
        "precision. Phase error: over the windows ending on the task's own action, the mean |robot progress - the "
        "window's progress through that action| (0 at the hand's setting off, 1 at its letting go; the robot's: frame / "
        "its first success); windows picked at random from the action would score about 0.33.",
        "",
        "Retrievable windows that end on each robot task's own action: "
        + ", ".join(f"{task} {n}" for task, n in results["windows_showing"].items()) + ".",
        "",
        "| robot stride | score | shortlist | scene precision | any | action precision | other action | phase error | "
        + " | ".join(tasks) + " |",
        "|---:|---|---|---:|---:|---:|---:|---:|" + "---:|" * len(tasks),
    ]
    for r in results["rows"]:
        lines.append(
            f"| {r['stride']} | {r['score']} | {r['shortlist']} | {r['precision']:.3f} | {r['any']:.3f} | "
            f"{r['action_precision']:.3f} | {r['other_action']:.3f} | "
            + ("-" if r.get("phase_error") is None else f"{r['phase_error']:.3f}") + " | "
            + " | ".join(f"{r['per_task_action'][k]:.3f}" for k in tasks) + " |"
        )
    if results.get("backends"):
        first = results["backends"][0]
        lines += ["", f"The policy's retrieval by text-search backend (robot stride 1, {first['texts']} texts, "
                  f"{first['instructions']} distinct robot instructions, so stage 1's text search ran that many times; recall@{top} "
                  "against the fp32 exact scan; search ms per robot window, all windows in one search after a warm-up; "
                  "exhaustive: nprobe >= nlist, every text list scanned, so recall is 1 by construction; a query whose "
                  "lists hold too few texts is searched again at twice the nprobe):", "",
                  f"| backend | exhaustive | recall@{top} | scene precision | action precision | other action | search ms |",
                  "|---|---|---:|---:|---:|---:|---:|"]  # fmt: skip
        lines += [f"| {r['backend']} | {'yes' if r['exhaustive'] else 'no'} | {r[f'recall@{top}']:.3f} | {r['precision']:.3f} | "
                  f"{r['action_precision']:.3f} | {r['other_action']:.3f} | {r['search_ms_per_window']:.2f} |" for r in results["backends"]]
    lines += ["", f"Share of the variance within windows of T = {t} steps:", "", "| series | within-window share |", "|---|---:|"]
    lines += [f"| {k} | {v:.3f} |" for k, v in results["within_window_variance"].items()]
    (RESULTS / f"{name}.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
