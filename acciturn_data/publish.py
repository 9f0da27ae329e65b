"""Publishing a release to the Hugging Face Hub, with its dataset card, Croissant metadata and
citation generated from the manifest.

``publish(release_dir, repo)`` stages the release plus ``README.md`` (dataset card: YAML header
with license, task categories, ``configs``/``data_files`` per split so the Hub viewer finds
the shards, citation), ``croissant.json`` (MLCommons Croissant 1.0 JSON-LD with the sha256 of
every file) and ``CITATION.cff``, uploads the staged folder to the dataset repo ``repo`` and
tags the commit ``v<version>`` (one revision per release version, which
``hf://datasets/OWNER/NAME@v<version>`` or ``load(..., version=...)`` select).
``dry_run=True`` only writes the staged folder.
"""

from __future__ import annotations

import datetime
import json
import os
import re
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Any, Dict, Optional

from .format import MANIFEST, UnsafePathError, join_inside
from .atomic import write_atomic
from .errors import AcciturnWarning, ReleaseError
from .release import Release, open_release
from .outputs import check_output, remove_ours

PAPER = {
    "title": "Accidental Turntables: Learning 3D Pose by Watching Objects Turn",
    "authors": [("Cheng", "Zezhou"), ("Gadelha", "Matheus"), ("Maji", "Subhransu")],
    "year": 2023,
    "arxiv": "2212.06300",
    "url": "https://people.cs.umass.edu/~zezhoucheng/acci-turn/",
}

BIBTEX = """@article{cheng2023accidental,
  title   = {Accidental Turntables: Learning 3D Pose by Watching Objects Turn},
  author  = {Cheng, Zezhou and Gadelha, Matheus and Maji, Subhransu},
  journal = {arXiv preprint arXiv:2212.06300},
  year    = {2023}
}"""

CROISSANT_CONTEXT = {
    "@language": "en", "@vocab": "https://schema.org/", "citeAs": "cr:citeAs", "column": "cr:column",
    "conformsTo": "dct:conformsTo", "cr": "http://mlcommons.org/croissant/", "rai": "http://mlcommons.org/croissant/RAI/",
    "data": {"@id": "cr:data", "@type": "@json"}, "dataType": {"@id": "cr:dataType", "@type": "@vocab"},
    "dct": "http://purl.org/dc/terms/", "equivalentProperty": "cr:equivalentProperty",
    "examples": {"@id": "cr:examples", "@type": "@json"}, "extract": "cr:extract", "field": "cr:field",
    "fileProperty": "cr:fileProperty", "fileObject": "cr:fileObject", "fileSet": "cr:fileSet", "format": "cr:format",
    "includes": "cr:includes", "isLiveDataset": "cr:isLiveDataset", "jsonPath": "cr:jsonPath", "key": "cr:key",
    "md5": "cr:md5", "parentField": "cr:parentField", "path": "cr:path", "recordSet": "cr:recordSet",
    "references": "cr:references", "regex": "cr:regex", "repeated": "cr:repeated", "replace": "cr:replace",
    "samplingRate": "cr:samplingRate", "sc": "https://schema.org/", "separator": "cr:separator", "source": "cr:source",
    "subField": "cr:subField", "transform": "cr:transform",
}

# index.parquet columns described in the Croissant record set (name, schema.org type, description)
_CROISSANT_FIELDS = [
    ("key", "sc:Text", "Sample key <video_id>__<frame_index:06d>; its members in the shard are <key>.jpg/.json/.mask.png."),
    ("video_id", "sc:Text", "Clip identifier."),
    ("frame_index", "sc:Integer", "Frame position in the source clip."),
    ("split", "sc:Text", "train, val or test."),
    ("category", "sc:Text", "Object category."),
    ("shard", "sc:Text", "Shard holding the sample, relative to the release root."),
    ("azimuth_deg", "sc:Float", "PASCAL3D+ azimuth of the calibrated rotation, degrees."),
    ("elevation_deg", "sc:Float", "PASCAL3D+ elevation of the calibrated rotation, degrees."),
    ("inplane_deg", "sc:Float", "PASCAL3D+ in-plane rotation of the calibrated rotation, degrees."),
    ("cali_err_deg", "sc:Float", "Calibration error of the clip, degrees."),
]


def _license(release: Release) -> str:
    return release.manifest.get("license") or "other"


def dataset_card(release: Release, repo: str) -> str:
    """The Hub dataset card (``README.md``) for ``release``."""
    m = release.manifest
    configs = [{"config_name": "default",
                "data_files": [{"split": s, "path": f"shards/{s}-*.tar"} for s in m["splits"]]}]
    header = {
        "license": _license(release).lower(),
        "task_categories": ["image-to-3d"],
        "tags": ["3d-pose-estimation", "viewpoint-estimation", "structure-from-motion", "webdataset"],
        "pretty_name": f"{m['name']} {m['version']}",
        "size_categories": [_size_category(sum(s["samples"] for s in m["splits"].values()))],
        "configs": configs,
    }
    import yaml

    lines = ["---", yaml.safe_dump(header, sort_keys=False).strip(), "---", "",
             f"# {m['name']} {m['version']}", "",
             "Object crops from videos in which objects turn, with per-frame camera-from-object rotations from "
             "structure from motion and per-clip calibrated rotations, following the method of *Accidental "
             "Turntables* (Cheng, Gadelha, Maji, 2023).", "",
             "| split | clips | samples | shards |", "|---|---|---|---|"]
    for split, info in m["splits"].items():
        lines.append(f"| {split} | {info['videos']} | {info['samples']} | {info['shards']} |")
    lines += ["", f"- schema version {m['schema_version']}; calibrated: {m['calibrated']}; categories: "
                  f"{', '.join(m['categories'])}",
              "- each shard member `<key>.jpg` is the crop, `<key>.json` the record (see docs/schema.md of "
              "acciturn-data), `<key>.mask.png` the optional mask",
              "- rotations are camera-from-object in OpenCV camera axes (x right, y down, z forward)", "",
              "## Loading", "", "```python", "import acciturn_data",
              f'ds = acciturn_data.load(split="train", max_cali_err=7, source="hf://datasets/{repo}@v{m["version"]}")',
              "```", "", "## Citation", "", "```bibtex", BIBTEX, "```", ""]
    return "\n".join(lines)


def _size_category(n: int) -> str:
    for bound, label in [(1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"), (1_000_000, "100K<n<1M")]:
        if n < bound:
            return label
    return "1M<n<10M"


def croissant(release: Release, base_url: str, date_published: Optional[str] = None) -> Dict[str, Any]:
    """MLCommons Croissant 1.0 metadata: every file with its sha256, and the index as a record set."""
    m = release.manifest
    files = [{"@type": "cr:FileObject", "@id": e["path"], "name": e["path"], "contentUrl": f"{base_url}/{e['path']}",
              "contentSize": f"{e['size']} B", "sha256": e["sha256"],
              "encodingFormat": "application/x-tar" if e["path"].endswith(".tar") else "application/x-parquet"}
             for e in m["files"]]
    fields = [{"@type": "cr:Field", "@id": f"samples/{name}", "name": name, "description": desc, "dataType": typ,
               "source": {"fileObject": {"@id": "index.parquet"}, "extract": {"column": name}}}
              for name, typ, desc in _CROISSANT_FIELDS]
    return {
        "@context": CROISSANT_CONTEXT,
        "@type": "sc:Dataset",
        "name": m["name"],
        "description": "Object crops with SfM and calibrated camera-from-object rotations from videos of turning "
                       "objects (Accidental Turntables).",
        "conformsTo": "http://mlcommons.org/croissant/1.0",
        "license": _license(release),
        "url": base_url,
        "version": m["version"],
        "datePublished": date_published or datetime.date.today().isoformat(),
        "citeAs": BIBTEX,
        "distribution": files,
        "recordSet": [{"@type": "cr:RecordSet", "@id": "samples", "name": "samples",
                       "description": "One record per sample (index.parquet).", "field": fields}],
    }


def dataset_citation(release: Release, repo: str) -> str:
    """``CITATION.cff`` for the dataset, with the paper as the preferred citation."""
    m = release.manifest
    authors = "\n".join(f"      - family-names: {f}\n        given-names: {g}" for f, g in PAPER["authors"])
    return (
        "cff-version: 1.2.0\n"
        'message: "If you use this dataset, please cite it and the method it follows."\n'
        f'title: "{m["name"]} {m["version"]}"\n'
        "type: dataset\n"
        f'version: "{m["version"]}"\n'
        "authors:\n  - name: \"acciturn-data developers\"\n"
        f'url: "https://huggingface.co/datasets/{repo}"\n'
        "preferred-citation:\n"
        "  type: article\n"
        f'  title: "{PAPER["title"]}"\n'
        "  authors:\n" + authors.replace("      ", "    ") + "\n"
        f"  year: {PAPER['year']}\n"
        '  journal: "arXiv preprint"\n'
        f'  url: "{PAPER["url"]}"\n'
        "  identifiers:\n    - type: other\n"
        f'      value: "arXiv:{PAPER["arxiv"]}"\n'
    )


def stage(release_dir: "str | os.PathLike", repo: str, out: "str | os.PathLike", *, overwrite: bool = False) -> Path:
    """Write the release files (hard links where possible) and the generated metadata to ``out``.

    ``out`` may be missing or empty; a staging folder written here before is replaced only with
    ``overwrite``; anything else (or ``out`` inside or above the release) is refused. Every path
    from the manifest is joined inside the release and inside ``out``.

    The release's files are staged as hard links, so nothing is ever written to a staged file
    in place: the generated ``README.md``, ``croissant.json`` and ``CITATION.cff`` are new files
    renamed into ``out``. A release whose manifest lists one of those names keeps its own file
    (the staged folder then still verifies), with an :class:`~acciturn_data.errors.AcciturnWarning`."""
    src, dst = Path(release_dir), Path(out)
    check_output(dst, "staging", overwrite=overwrite, inputs=[src])
    release = open_release(release_dir)
    if dst.exists() and any(dst.iterdir()):
        remove_ours(dst)  # our earlier staging, replaced as asked
    dst.mkdir(parents=True, exist_ok=True)
    where = f"{src / MANIFEST}"
    for entry in release.manifest["files"] + [{"path": MANIFEST, "sha256": None}]:
        rel = entry["path"]
        try:  # both ends stay inside their folders, whatever the manifest says
            source = join_inside(src, rel, where, target_name=entry["sha256"])
            target = join_inside(dst, rel, where)
        except UnsafePathError as exc:
            raise ReleaseError(str(exc)) from None
        target.parent.mkdir(parents=True, exist_ok=True)
        if target.is_symlink() or target.exists():
            target.unlink()
        try:
            os.link(source, target)
        except OSError:
            shutil.copy2(source, target)
    base_url = f"https://huggingface.co/datasets/{repo}/resolve/v{release.version}"
    generated = {"README.md": lambda: dataset_card(release, repo),
                 "croissant.json": lambda: json.dumps(croissant(release, base_url), indent=2) + "\n",
                 "CITATION.cff": lambda: dataset_citation(release, repo)}
    listed = {e["path"] for e in release.manifest["files"]}
    for name, text in generated.items():
        if name in listed:  # the release's own file, staged above: it stays as its manifest lists it
            warnings.warn(f"{src / name}: the release lists its own {name} in {MANIFEST}; staged as it is, "
                          f"instead of the generated one", AcciturnWarning, stacklevel=2)
            continue
        # a new file renamed into place: never a write through a link into the release
        write_atomic(join_inside(dst, name, where), text())
    return dst


def publish(
    release_dir: "str | os.PathLike",
    repo: str,
    *,
    dry_run: bool = False,
    out: Optional["str | os.PathLike"] = None,
    token: Optional[str] = None,
    private: bool = False,
    overwrite: bool = False,
) -> Path:
    """Stage the release with its metadata (see :func:`stage`) and, unless ``dry_run``, upload it
    to the dataset repo ``repo`` and tag the commit ``v<version>``. Returns the staging folder:
    ``out``; without it ``<release>.publish`` next to the release, or for a ``dry_run`` a new
    temporary folder (``acciturn-publish-NAME-VERSION-*`` in :func:`tempfile.gettempdir`,
    which the caller removes), so that a dry run leaves nothing next to the release."""
    release = open_release(release_dir)
    if out is None and dry_run:
        label = re.sub(r"[^A-Za-z0-9._-]", "_", f"{release.name}-{release.version}")[:80]  # never a path
        out = tempfile.mkdtemp(prefix=f"acciturn-publish-{label}-")
    staged = stage(release_dir, repo, out or Path(release_dir).with_name(Path(release_dir).name + ".publish"),
                   overwrite=overwrite)
    if dry_run:
        return staged
    from huggingface_hub import HfApi

    from .transfer import TransferConfig

    api = HfApi(endpoint=TransferConfig().hf_endpoint or None, token=token)
    api.create_repo(repo, repo_type="dataset", exist_ok=True, private=private)
    info = api.upload_folder(repo_id=repo, repo_type="dataset", folder_path=str(staged),
                             commit_message=f"{release.name} {release.version}")
    api.create_tag(repo, tag=f"v{release.version}", repo_type="dataset", revision=getattr(info, "oid", None))
    return staged
