"""Keyframes against synthetic videos with known cuts; images; broken files."""

import cv2
import numpy as np
import pytest

from capa.core.errors import InputError
from capa.perception.frames import MAX_SIDE, KeyframeOptions, MediaError, image_keyframe, keyframes, walk
from capa.synth.video import write_clip, write_dataset


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("videos"), tasks=6, clips=2, seed=3)


EXACT = KeyframeOptions(frame_skip=0)


def test_one_keyframe_per_scene_at_its_middle(clips):
    for clip in clips:
        frames = keyframes(clip.path, EXACT)
        starts = [f.scene[0] for f in frames]
        assert starts == [0, *clip.cuts], clip
        ends = [f.scene[1] for f in frames]
        assert ends == [c - 1 for c in clip.cuts] + [clip.frames - 1]
        for f in frames:
            assert f.index == (f.scene[0] + f.scene[1]) // 2
            assert f.time == pytest.approx(f.index / 25)


def test_the_default_frame_skip_places_cuts_within_one_frame(clips):
    for clip in clips:
        found = [f.scene[0] for f in keyframes(clip.path)][1:]
        assert len(found) == len(clip.cuts)
        assert all(abs(a - b) <= 1 for a, b in zip(found, clip.cuts)), (found, clip.cuts)


def test_the_content_detector_finds_the_same_cuts(clips):
    clip = clips[2]
    frames = keyframes(clip.path, KeyframeOptions(detector="content", frame_skip=0))
    assert [f.scene[0] for f in frames][1:] == clip.cuts


def test_max_frames_keeps_the_longest_scenes_in_order(tmp_path):
    clip = write_clip(tmp_path / "c.mp4", "walking", np.random.default_rng(1), scenes=5)
    lengths = np.diff([0, *clip.cuts, clip.frames])
    frames = keyframes(clip.path, KeyframeOptions(max_frames=2, frame_skip=0))
    longest = sorted(np.argsort(-lengths, kind="stable")[:2])
    assert [f.scene[0] for f in frames] == [([0, *clip.cuts])[i] for i in longest]


def test_a_long_min_scene_len_merges_short_scenes(clips):
    frames = keyframes(clips[0].path, KeyframeOptions(min_scene_len=10))
    assert len(frames) == 1


def test_frames_are_resized_and_jpeg_encoded(tmp_path):
    big = tmp_path / "big.png"
    cv2.imwrite(str(big), np.full((1080, 1920, 3), 90, np.uint8))
    frame = image_keyframe(big)
    assert (frame.width, frame.height) == (MAX_SIDE, 378)
    assert frame.jpeg[:2] == b"\xff\xd8"
    small = tmp_path / "small.webp"
    cv2.imwrite(str(small), np.full((100, 50, 3), 90, np.uint8))
    assert (image_keyframe(small).width, image_keyframe(small).height) == (50, 100)


def test_keyframe_times_use_the_videos_frame_rate(tmp_path):
    clip = write_clip(tmp_path / "slow.mp4", "walking", np.random.default_rng(4), fps=10, scenes=3)
    frames = keyframes(clip.path, EXACT)
    assert [f.time for f in frames] == pytest.approx([f.index / 10 for f in frames])


def test_video_keyframes_are_resized_too(tmp_path):
    clip = write_clip(tmp_path / "wide.mp4", "drinking", np.random.default_rng(0), size=(1280, 720), scenes=1)
    (frame,) = keyframes(clip.path)
    assert max(frame.width, frame.height) == MAX_SIDE


@pytest.mark.parametrize("content", [b"", b"\x00\x01garbage" * 500])
def test_empty_and_corrupt_files_are_media_errors(tmp_path, content):
    for name in ("bad.mp4", "bad.jpg"):
        path = tmp_path / name
        path.write_bytes(content)
        with pytest.raises(MediaError):
            keyframes(path)


def test_a_truncated_video_is_a_media_error(clips, tmp_path):
    data = clips[0].path.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(MediaError):
        keyframes(cut)


def test_a_non_media_file_is_a_media_error(tmp_path):
    notes = tmp_path / "notes.txt"
    notes.write_text("hello")
    with pytest.raises(MediaError, match="not a video or image"):
        keyframes(notes)


def test_walk_finds_media_and_skips_hidden_and_sidecars(tmp_path):
    for rel in ("a/x.mp4", "a/x.mp4.keywords.json", "a/.hidden/y.mp4", "b/z.JPG", "notes.txt"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(b"1")
    assert [p.relative_to(tmp_path).as_posix() for p in walk([tmp_path])] == ["a/x.mp4", "b/z.JPG"]
    with pytest.raises(InputError, match="no such file"):
        list(walk([tmp_path / "missing"]))
