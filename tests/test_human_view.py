"""arvrm-view-human: contact sheet and MP4 of a converted episode, errors."""

import json

import numpy as np
import pytest
from human_synthetic import convert_config, make_manifest_corpus

from lerobot_arvrm.human.convert import convert
from lerobot_arvrm.human.view import main

pytest.importorskip("matplotlib")

REPO = "local/human_view_test"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    corpus = make_manifest_corpus(tmp_path_factory.mktemp("corpus"))
    root = tmp_path_factory.mktemp("converted") / "ds"
    convert(convert_config(corpus, root, repo_id=REPO, resolution=32, video=True))
    return root


def test_sheet_and_video(dataset, tmp_path, capsys):
    import av
    from PIL import Image

    lengths = [
        e["length"]
        for e in json.loads((dataset / "meta" / "arvrm_human.json").read_text())["episodes"]
    ]
    out = tmp_path / "view"
    assert (
        main(["--root", str(dataset), "--repo-id", REPO, "--episode", "2", "--output", str(out)])
        == 0
    )
    sheet, video = out / "episode_000002_sheet.png", out / "episode_000002.mp4"
    assert str(sheet) in capsys.readouterr().out

    image = np.asarray(Image.open(sheet).convert("RGB"))
    assert image.shape[0] > 100 and image.shape[1] > 100
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 50  # frames and hands, not a blank page
    with av.open(str(video)) as container:
        frames = list(container.decode(video=0))
    assert len(frames) == lengths[2]
    assert frames[0].width % 2 == 0 and frames[0].height % 2 == 0


def test_bad_episode_and_root(dataset, tmp_path, capsys):
    args = ["--repo-id", REPO, "--output", str(tmp_path / "view")]
    assert main(["--root", str(dataset), "--episode", "3", *args]) == 2
    assert "--episode 3" in (err := capsys.readouterr().err) and "episodes 0 to 2" in err
    assert main(["--root", str(tmp_path / "nowhere"), *args]) == 2
    assert "no meta/info.json" in capsys.readouterr().err
    assert not (tmp_path / "view").exists()
