import cv2
import numpy as np
import pytest

from recon.scene_io import SceneConfig, SceneError, load_scene


def _frames(n=4, h=48, w=64, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)


def _write(folder, frames, ext=".png", names=None):
    folder.mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(frames):
        name = names[i] if names else f"{i:05d}{ext}"
        cv2.imwrite(str(folder / name), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))


def test_frames_folder_natural_order_and_resize(tmp_path):
    frames = _frames(3, 40, 80)
    _write(tmp_path / "f", frames, names=["f10.png", "f2.png", "f1.png"])
    scene = load_scene(tmp_path / "f", width=40)
    v = scene.video
    assert v.names == ["f1.png", "f2.png", "f10.png"]
    assert v.frames.shape == (3, 20, 40, 3) and v.frames.dtype == np.uint8
    assert v.full_size == (80, 40)
    # order follows the natural sort: f1 is frames[2], resized
    ref = cv2.resize(frames[2], (40, 20), interpolation=cv2.INTER_AREA)
    assert np.abs(v.frames[0].astype(int) - ref).max() <= 1
    assert v.gt_masks is None and scene.cameras is None


def test_frames_are_resized_as_they_are_decoded(tmp_path):
    """A clip is never held at full size: the peak of the memory that numpy allocates while
    loading 20 frames stays below 8 full-size frames (the full stack would be 20), for a folder of
    frames and for a video file, and the frames equal the resize of the full ones."""
    import tracemalloc

    frames = _frames(20, 300, 400)
    _write(tmp_path / "f", frames)
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (400, 300))
    sources = [tmp_path / "f"]
    if writer.isOpened():
        for f in frames:
            writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
        writer.release()
        sources.append(path)
    full = frames[0].nbytes
    for src in sources:
        tracemalloc.start()
        try:
            v = load_scene(src, width=40).video
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert v.frames.shape == (20, 30, 40, 3) and v.full_size == (400, 300)
        assert peak < 8 * full, f"{src.name}: peak {peak} bytes, a full frame is {full}"
    v = load_scene(tmp_path / "f", width=40).video
    ref = np.stack([cv2.resize(f, (40, 30), interpolation=cv2.INTER_AREA) for f in frames])
    assert np.array_equal(v.frames, ref)


def test_width_zero_keeps_source_size_and_never_upsamples(tmp_path):
    _write(tmp_path / "f", _frames(2, 30, 50))
    assert load_scene(tmp_path / "f", width=0).video.frames.shape == (2, 30, 50, 3)
    assert load_scene(tmp_path / "f", width=100).video.frames.shape == (2, 30, 50, 3)


def test_stride_start_max_frames(tmp_path):
    _write(tmp_path / "f", _frames(10))
    v = load_scene(tmp_path / "f", SceneConfig(start=1, stride=3, max_frames=2, width=0)).video
    assert v.names == ["00001.png", "00004.png"]
    with pytest.raises(SceneError, match="keep 1 of 10"):
        load_scene(tmp_path / "f", start=9)


def _davis(tmp_path, n=3, h=48, w=64):
    root = tmp_path / "davis"
    frames = _frames(n, h, w)
    _write(root / "JPEGImages/480p/dog", frames, ext=".jpg")
    ann = root / "Annotations/480p/dog"
    ann.mkdir(parents=True)
    masks = np.zeros((n, h, w), np.uint8)
    masks[:, 10:30, 20:40] = 255
    for i, m in enumerate(masks):
        cv2.imwrite(str(ann / f"{i:05d}.png"), m)
    return root, masks > 0


def test_davis_root_with_sequence_and_direct_path(tmp_path):
    root, masks = _davis(tmp_path)
    v = load_scene(root, sequence="dog", width=32).video
    assert v.frames.shape == (3, 24, 32, 3)
    assert v.gt_masks.shape == (3, 24, 32) and v.gt_masks.dtype == bool
    assert np.array_equal(v.gt_masks_full, masks)  # full resolution kept for scoring
    assert np.array_equal(v.masks_for_scoring, masks)
    assert v.gt_masks[:, 5:15, 10:20].all() and not v.gt_masks[:, :4].any()
    v2 = load_scene(root / "JPEGImages/480p/dog", width=32).video
    assert np.array_equal(v2.gt_masks, v.gt_masks)
    with pytest.raises(SceneError, match="choose a sequence.*dog"):
        load_scene(root)
    with pytest.raises(SceneError, match="'cat' not found.*dog"):
        load_scene(root, sequence="cat")


def test_davis_sequence_given_as_a_relative_path_keeps_its_masks(tmp_path, monkeypatch):
    root, masks = _davis(tmp_path)
    monkeypatch.chdir(root / "JPEGImages/480p/dog")
    assert np.array_equal(load_scene(".", width=0).video.gt_masks, masks)
    monkeypatch.chdir(root / "JPEGImages/480p")
    assert np.array_equal(load_scene("../480p/dog", width=0).video.gt_masks, masks)


def test_folder_of_sequence_folders_names_them(tmp_path):
    root, _ = _davis(tmp_path)
    with pytest.raises(SceneError, match=r"holds folders \(dog\): pass one of them"):
        load_scene(root / "JPEGImages/480p")


def test_rgba_masks_count_opaque_coloured_pixels_or_the_alpha(tmp_path):
    _write(tmp_path / "s/images", _frames(3))
    (tmp_path / "s/masks").mkdir()
    opaque = np.zeros((48, 64, 4), np.uint8)
    opaque[..., 3] = 255  # an opaque black mask with a white square
    opaque[5:10, 5:10, :3] = 255
    cutout = np.zeros((48, 64, 4), np.uint8)
    cutout[..., :3] = 255  # white everywhere, transparent except the square
    cutout[5:10, 5:10, 3] = 255
    in_alpha = np.zeros((48, 64, 4), np.uint8)
    in_alpha[5:10, 5:10, 3] = 255  # black everywhere, the mask in the alpha channel
    for i, m in enumerate((opaque, cutout, in_alpha)):
        cv2.imwrite(str(tmp_path / f"s/masks/{i:05d}.png"), m)
    v = load_scene(tmp_path / "s", width=0).video
    assert v.gt_masks.sum(axis=(1, 2)).tolist() == [25, 25, 25]
    assert v.gt_masks[:, 5:10, 5:10].all()


def test_images_and_masks_folders(tmp_path):
    _write(tmp_path / "s/images", _frames(3))
    (tmp_path / "s/masks").mkdir()
    for i in range(3):
        m = np.zeros((48, 64), np.uint8)
        m[i : i + 5] = 255
        name = f"{i:05d}.png.png" if i == 0 else f"{i:05d}.png"  # COLMAP-style name accepted too
        cv2.imwrite(str(tmp_path / "s/masks" / name), m)
    v = load_scene(tmp_path / "s", width=0).video
    assert v.gt_masks.sum(axis=(1, 2)).tolist() == [5 * 64] * 3


def test_mask_errors_wrong_count_and_size(tmp_path):
    _write(tmp_path / "s/images", _frames(3))
    (tmp_path / "s/masks").mkdir()
    cv2.imwrite(str(tmp_path / "s/masks/00000.png"), np.zeros((48, 64), np.uint8))
    with pytest.raises(SceneError, match=r"no mask for 2 of the 3 frames \(first: 00001.png"):
        load_scene(tmp_path / "s")
    for i in (1, 2):
        cv2.imwrite(str(tmp_path / f"s/masks/{i:05d}.png"), np.zeros((10, 10), np.uint8))
    with pytest.raises(SceneError, match="00001.png is 10x10 but the frames are 64x48"):
        load_scene(tmp_path / "s")


def test_empty_one_frame_and_non_image_folders(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(
        SceneError, match=r"no image frames \(\*.jpg, .*\*.webp, \*.bmp\) in .*empty. It is empty"
    ):
        load_scene(tmp_path / "empty")
    _write(tmp_path / "one", _frames(1))
    with pytest.raises(SceneError, match="only 1 frame"):
        load_scene(tmp_path / "one")
    (tmp_path / "txt").mkdir()
    (tmp_path / "txt/readme.txt").write_text("x")
    (tmp_path / "txt/clip.mp4").write_bytes(b"")
    with pytest.raises(SceneError, match="clip.mp4\\): pass that file instead"):
        load_scene(tmp_path / "txt")
    with pytest.raises(SceneError, match="does not exist"):
        load_scene(tmp_path / "nope")
    with pytest.raises(SceneError, match="single image"):
        load_scene(tmp_path / "one/00000.png")


def test_stray_files_ignored_with_note(tmp_path):
    _write(tmp_path / "f", _frames(2))
    (tmp_path / "f/notes.txt").write_text("x")
    (tmp_path / "f/.DS_Store").write_text("x")
    scene = load_scene(tmp_path / "f")
    assert len(scene.video) == 2
    assert any("notes.txt" in n for n in scene.notes)


def test_corrupt_and_mixed_sizes(tmp_path):
    _write(tmp_path / "c", _frames(2))
    (tmp_path / "c/00002.png").write_bytes(b"not a png")
    with pytest.raises(SceneError, match="00002.png cannot be decoded"):
        load_scene(tmp_path / "c")
    _write(tmp_path / "m", _frames(2))
    _write(tmp_path / "m", _frames(1, 20, 20), names=["00005.png"])
    with pytest.raises(SceneError, match="00005.png is 20x20 but 00000.png is 64x48"):
        load_scene(tmp_path / "m")


def test_gray_rgba_16bit_converted_float_refused(tmp_path):
    d = tmp_path / "g"
    d.mkdir()
    gray = np.full((48, 64), 100, np.uint8)
    cv2.imwrite(str(d / "0.png"), gray)
    rgba = np.zeros((48, 64, 4), np.uint8)
    rgba[..., 0] = 200  # blue in BGRA
    rgba[..., 3] = 128
    cv2.imwrite(str(d / "1.png"), rgba)
    cv2.imwrite(str(d / "2.png"), np.full((48, 64, 3), 65535, np.uint16))
    scene = load_scene(d, width=0)
    f = scene.video.frames
    assert f.dtype == np.uint8 and f.shape == (3, 48, 64, 3)
    assert (f[0] == 100).all()
    assert tuple(f[1, 0, 0]) == (0, 0, 200)  # RGB order
    assert (f[2] == 255).all()
    text = " ".join(scene.notes)
    assert "grayscale" in text and "RGBA" in text and "16-bit" in text
    e = tmp_path / "e"
    e.mkdir()
    for i in range(2):
        cv2.imwrite(str(e / f"{i}.png"), np.zeros((8, 8, 3), np.uint8))
    from recon import scene_io as rio

    with pytest.raises(SceneError, match="float32 pixels are not supported"):
        rio._to_rgb8(np.zeros((8, 8, 3), np.float32), "x.exr", {})


def test_video_file(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG avi")
    for i in range(6):
        writer.write(np.full((48, 64, 3), 40 * i, np.uint8))
    writer.release()
    v = load_scene(path, stride=2, width=32).video
    assert v.names == ["00000.png", "00002.png", "00004.png"]
    assert v.frames.shape == (3, 24, 32, 3)
    assert v.fps == pytest.approx(10.0)
    assert abs(int(v.frames[1].mean()) - 80) <= 3
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"garbage")
    with pytest.raises(
        SceneError, match="bad.mp4 cannot be opened as a video|bad.mp4 gave 0 frame"
    ):
        load_scene(bad)


def test_colmap_model_cameras_reused(tmp_path):
    from recon.colmap_io import write_colmap_text
    from recon.types import Cameras

    _write(tmp_path / "s/images", _frames(3, 48, 64))
    K = np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]])
    T = np.stack([np.eye(4)] * 2)
    T[1, 0, 3] = 0.5
    # the model knows frames 0 and 2 only
    write_colmap_text(
        tmp_path / "s/sparse/0", Cameras(np.stack([K, K]), T, 64, 48, ["00000.png", "00002.png"])
    )
    scene = load_scene(tmp_path / "s", width=32)
    assert scene.video.names == ["00000.png", "00002.png"]
    assert any("dropped" in n for n in scene.notes)
    cams = scene.cameras
    assert (cams.width, cams.height) == (32, 24)
    assert cams.K[0, 0, 0] == pytest.approx(25.0) and cams.K[0, 0, 2] == pytest.approx(16.0)
    assert cams.T_cam_world[1, 0, 3] == pytest.approx(0.5)
    assert load_scene(tmp_path / "s", use_colmap=False).cameras is None


@pytest.mark.parametrize("ext", [".tif", ".webp", ".bmp"])
def test_frames_in_other_formats_that_opencv_reads(tmp_path, ext):
    frames = _frames(3)
    _write(tmp_path / "f", frames, ext=ext)
    v = load_scene(tmp_path / "f", width=0).video
    assert v.frames.shape == (3, 48, 64, 3)
    if ext != ".webp":  # lossy by default
        assert np.array_equal(v.frames, frames)


def test_masks_that_match_no_frame_are_named(tmp_path):
    _write(tmp_path / "s/images", _frames(3))
    (tmp_path / "s/masks").mkdir()
    for name in ("00000.png", "00001.png", "00002.png", "frame_7.png"):
        cv2.imwrite(str(tmp_path / "s/masks" / name), np.zeros((48, 64), np.uint8))
    scene = load_scene(tmp_path / "s", width=0)
    assert any("1 mask file(s)" in n and "frame_7.png" in n for n in scene.notes), scene.notes
    # masks of frames left out by the selection belong to a frame: no note
    scene = load_scene(tmp_path / "s", width=0, max_frames=2)
    assert sum("match no frame" in n for n in scene.notes) == 1
