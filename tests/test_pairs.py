import numpy as np
import pytest

import acciturn_data
from acciturn_data import so3
from acciturn_data.pairs import PairSampler, eligible_pairs, stream_pairs


@pytest.fixture(scope="module")
def ds(release):
    return acciturn_data.load(split=None, source=release)


def test_eligibility_respects_gap_and_angle(ds):
    R = ds.R_sfm()
    sampler = PairSampler.from_dataset(ds, min_gap=2, max_gap=5, min_angle_deg=20, max_angle_deg=120, seed=0)
    pairs = list(sampler)
    assert pairs
    vids = np.asarray(ds.video_ids)
    pos_in_clip = {}
    for vid in set(ds.video_ids):
        for k, p in enumerate(np.flatnonzero(vids == vid)):
            pos_in_clip[p] = k
    for i, j in pairs:
        assert vids[i] == vids[j]
        assert 2 <= abs(pos_in_clip[i] - pos_in_clip[j]) <= 5
        assert 20 <= so3.geodesic_deg(R[i], R[j]) <= 120


def test_eligible_pairs_brute_force():
    rng = np.random.default_rng(0)
    R = so3.random_rotations(9, rng)
    got = {tuple(p) for p in eligible_pairs(R, 1, 3, 30, 150).tolist()}
    want = {(a, b) for a in range(9) for b in range(9)
            if a != b and abs(a - b) <= 3 and 30 <= so3.geodesic_deg(R[a], R[b]) <= 150}
    assert got == want


def test_balance_across_videos(ds):
    sampler = PairSampler.from_dataset(ds, pairs_per_video=5, seed=1)
    counts = {}
    for i, _ in sampler:
        counts[ds.video_ids[i]] = counts.get(ds.video_ids[i], 0) + 1
    assert set(counts.values()) == {5} and len(counts) == len(set(ds.video_ids))


def test_deterministic_and_epoch_dependent(ds):
    a = PairSampler.from_dataset(ds, seed=3)
    b = PairSampler.from_dataset(ds, seed=3)
    assert list(a) == list(b)
    e0 = list(a)
    a.set_epoch(1)
    assert list(a) != e0


def test_ranks_split_the_epoch(ds):
    full = [tuple(p) for p in PairSampler.from_dataset(ds, seed=5, rank=0, world_size=1).epoch_pairs().tolist()]
    parts = [list(PairSampler.from_dataset(ds, seed=5, rank=r, world_size=3)) for r in range(3)]
    assert sum(parts, []) == full


def test_state_dict_resumes_mid_epoch(ds):
    sampler = PairSampler.from_dataset(ds, seed=8)
    sampler.set_epoch(2)
    it = iter(sampler)
    head = [next(it) for _ in range(7)]
    state = sampler.state_dict()
    rest = list(it)
    resumed = PairSampler.from_dataset(ds, seed=0)
    resumed.load_state_dict(state)
    assert list(resumed) == rest
    assert head + rest == list(sampler)


def test_stream_pairs_inside_workers_match_single_process(release):
    torch = pytest.importorskip("torch")
    from torch.utils.data import DataLoader, IterableDataset

    class Pairs(IterableDataset):
        def __init__(self, ds):
            self.ds = ds

        def __iter__(self):
            for a, b in stream_pairs(iter(self.ds), seed=4, epoch=0, min_gap=1):
                assert a["video_id"] == b["video_id"]
                yield f"{a['key']}|{b['key']}"

    def run(workers):
        ds = acciturn_data.load(split=None, source=release, partition="video")
        return sorted(k for batch in DataLoader(Pairs(ds), batch_size=8, num_workers=workers) for k in batch)

    single, multi = run(0), run(2)
    assert single == multi and len(single) == len(acciturn_data.load(split=None, source=release))


def test_pair_options_equal_the_keyword_form(ds, release):
    from acciturn_data.pairs import PairOptions

    kw = dict(min_gap=2, max_gap=5, min_angle_deg=10.0, max_angle_deg=120.0, pairs_per_video=7)
    opts = PairOptions(**kw)
    a = PairSampler.from_dataset(ds, seed=2, **kw)
    b = PairSampler.from_dataset(ds, seed=2, options=opts)
    for epoch in (0, 3):
        a.set_epoch(epoch)
        b.set_epoch(epoch)
        np.testing.assert_array_equal(a.epoch_pairs(), b.epoch_pairs())
    assert len(a.epoch_pairs()) == 7 * len(set(ds.video_ids))
    stream = acciturn_data.load(split=None, source=release, partition="video")
    keys = lambda it: [(x["key"], y["key"]) for x, y in it]  # noqa: E731
    assert keys(stream_pairs(iter(stream), seed=1, **kw)) == keys(stream_pairs(iter(stream), seed=1, options=opts))
    with pytest.raises(TypeError, match="min_gap"):
        PairSampler.from_dataset(ds, options=opts, min_gap=3)


def test_pair_options_from_json_checks_keys_and_types():
    from acciturn_data.errors import ConfigError
    from acciturn_data.pairs import PairOptions

    assert PairOptions.from_dict({"pairs_per_video": 4}) == PairOptions(pairs_per_video=4)
    assert PairOptions.from_dict(PairOptions().to_dict()) == PairOptions()
    assert list(PairOptions().to_dict()) == ["min_gap", "max_gap", "min_angle_deg", "max_angle_deg", "pairs_per_video"]
    with pytest.raises(ConfigError, match=r"pairs\.gap: unknown key"):
        PairOptions.from_dict({"gap": 1})
    with pytest.raises(ConfigError, match=r"pairs\.min_gap: expected an integer, got '2'"):
        PairOptions.from_dict({"min_gap": "2"})
    with pytest.raises(ConfigError, match=r"pairs\.max_angle_deg: expected a number, got None$"):
        PairOptions.from_dict({"max_angle_deg": None})
