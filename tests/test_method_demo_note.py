"""``make demo`` says what its calibration errors mean at its scale (a stage 1 trained on a
couple of clips memorises them) and points to ``make bench-method`` for the real test."""

from builders.demo import demo_scale_note


def test_the_demo_note_names_the_clip_count_memorisation_and_the_real_test():
    note = demo_scale_note(2)
    flat = " ".join(note.split())
    assert "only 2 training clips" in flat and "memorises each of them" in flat
    assert "not that its SfM is right" in flat and "`make bench-method`" in flat
    assert all(len(line) <= 120 for line in note.splitlines())
    assert "only 1 training clip " in " ".join(demo_scale_note(1).split())
