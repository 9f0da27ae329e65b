"""Staging a release for the Hub never writes into the release it stages."""

import hashlib
import warnings

import pytest

from acciturn_data import AcciturnWarning
from acciturn_data.publish import publish
from acciturn_data.testing import make_release
from acciturn_data.verify import verify_release

from conftest import reseal

METADATA = {"README.md": "# the release's own card\n", "CITATION.cff": "cff-version: 1.2.0\n",
            "croissant.json": '{"name": "its own"}\n'}


def _digests(root):
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("listed", [["README.md"], ["CITATION.cff"], ["croissant.json"], sorted(METADATA)])
def test_staging_never_writes_through_a_link_into_the_release(tmp_path, listed):
    release = make_release(tmp_path / "rel", videos=2, frames=3)
    for name in listed:
        (release / name).write_text(METADATA[name])
    reseal(release)  # the manifest lists them: they are files of the release
    before = _digests(release)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        staged = publish(release, "me/data", dry_run=True, out=tmp_path / "stage")
    assert _digests(release) == before, "staging modified the release it stages"
    assert verify_release(release) == []
    assert verify_release(staged) == []  # the staged copy carries the release's own files as listed
    for name in listed:
        assert (staged / name).read_text() == METADATA[name]
    said = [str(w.message) for w in caught if issubclass(w.category, AcciturnWarning)]
    assert len(said) == len(listed) and all(any(name in s for s in said) for name in listed), said
    generated = set(METADATA) - set(listed)
    assert all((staged / name).is_file() and (staged / name).read_text() != "" for name in generated)
    if "README.md" not in listed:
        assert "Accidental Turntables" in (staged / "README.md").read_text()
