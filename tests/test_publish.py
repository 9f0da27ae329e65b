"""Generated dataset card, Croissant metadata and citations pass their official validators."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from acciturn_data.publish import publish

ROOT = Path(__file__).resolve().parents[1]


def _cffconvert():
    exe = os.environ.get("CFFCONVERT") or str(ROOT / ".venv" / "cffconvert-env" / "bin" / "cffconvert")
    if not Path(exe).exists() and not shutil.which(exe):
        pytest.skip("cffconvert not installed (make test installs it in .venv/cffconvert-env)")
    return exe


@pytest.fixture(scope="module")
def staged(release, tmp_path_factory):
    out = tmp_path_factory.mktemp("pub") / "staged"
    res = subprocess.run([sys.executable, "-m", "acciturn_data.cli", "publish", str(release), "--repo",
                          "acciturn/cars-fixture", "--dry-run", "--out", str(out)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "dry run" in res.stdout
    return out


def test_staged_folder_is_a_loadable_release(staged, release):
    import acciturn_data

    assert {"README.md", "croissant.json", "CITATION.cff", "manifest.json", "index.parquet"} <= {p.name for p in staged.iterdir()}
    assert len(acciturn_data.load(split=None, source=staged)) == len(acciturn_data.load(split=None, source=release))


def test_dataset_card_parses_with_huggingface_hub(staged):
    from huggingface_hub import DatasetCard

    card = DatasetCard.load(staged / "README.md")
    data = card.data.to_dict()
    assert data["license"] == "cc0-1.0"
    splits = {f["split"]: f["path"] for f in data["configs"][0]["data_files"]}
    assert splits["train"] == "shards/train-*.tar" and set(splits) == {"train", "val", "test"}
    assert "Accidental Turntables" in card.text and "@article" in card.text


def test_croissant_validates(staged):
    exe = Path(sys.executable).with_name("mlcroissant")
    res = subprocess.run([str(exe), "validate", "--jsonld", str(staged / "croissant.json")], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
    doc = json.loads((staged / "croissant.json").read_text())
    manifest = json.loads((staged / "manifest.json").read_text())
    assert {d["@id"]: d["sha256"] for d in doc["distribution"]} == {e["path"]: e["sha256"] for e in manifest["files"]}


def test_citations_validate(staged):
    exe = _cffconvert()
    for path in (ROOT / "CITATION.cff", staged / "CITATION.cff"):
        res = subprocess.run([exe, "--validate", "-i", str(path)], capture_output=True, text=True)
        assert res.returncode == 0, f"{path}: {res.stdout}{res.stderr}"


def test_staging_never_replaces_a_users_folder(release, tmp_path):
    from acciturn_data.publish import stage
    from acciturn_data.outputs import OutputError

    out = tmp_path / "mine"
    out.mkdir()
    (out / "index.parquet").write_bytes(b"my own file")
    with pytest.raises(OutputError, match="mine"):
        stage(release, "acciturn/cars-fixture", out)
    assert (out / "index.parquet").read_bytes() == b"my own file" and len(list(out.iterdir())) == 1
    staged = stage(release, "acciturn/cars-fixture", tmp_path / "ours")
    with pytest.raises(OutputError, match="--overwrite"):
        stage(release, "acciturn/cars-fixture", staged)
    assert stage(release, "acciturn/cars-fixture", staged, overwrite=True) == staged
    assert (staged / "croissant.json").is_file()
