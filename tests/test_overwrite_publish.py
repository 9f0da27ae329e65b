"""``acciturn publish --dry-run``: the staging folder never replaces what the project did not write."""

import subprocess
import sys

from acciturn_data.testing import make_release


def _publish(release, out, *extra):
    res = subprocess.run([sys.executable, "-m", "acciturn_data.cli", "publish", str(release), "--repo", "me/data",
                          "--dry-run", "--out", str(out), *extra], capture_output=True, text=True)
    return res.returncode, res.stderr.strip()


def test_staging_never_replaces_a_users_folder(tmp_path):
    release = make_release(tmp_path / "rel", videos=2, frames=3)
    out = tmp_path / "stage"
    out.mkdir()
    (out / "README.md").write_text("my own readme")
    for extra in ([], ["--overwrite"]):
        rc, err = _publish(release, out, *extra)
        assert rc == 2 and len(err.splitlines()) == 1 and str(out) in err and "not an acciturn release" in err, err
    assert (out / "README.md").read_text() == "my own readme" and len(list(out.iterdir())) == 1


def test_staging_replaces_its_own_folder_only_when_asked(tmp_path):
    release = make_release(tmp_path / "rel", videos=2, frames=3)
    out = tmp_path / "stage"
    assert _publish(release, out)[0] == 0
    rc, err = _publish(release, out)
    assert rc == 2 and "--overwrite" in err and len(err.splitlines()) == 1
    (out / "notes.txt").write_text("mine")
    rc, err = _publish(release, out, "--overwrite")
    assert rc == 2 and "notes.txt" in err and (out / "notes.txt").exists()
    (out / "notes.txt").unlink()
    assert _publish(release, out, "--overwrite")[0] == 0
    assert (out / "croissant.json").exists() and (out / "manifest.json").exists()


def test_staging_inside_the_release_is_refused(tmp_path):
    release = make_release(tmp_path / "rel", videos=2, frames=3)
    rc, err = _publish(release, release / "staged")
    assert rc == 2 and "is inside the input" in err and not (release / "staged").exists()
