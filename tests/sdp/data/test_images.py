"""Camera frames (`<camera>_image`, uint8 (T, H, W, 3)) in robomimic HDF5: round trip, storage,
and every malformed case refused naming the key, by the reader and by the upload validator."""

import re

import h5py
import numpy as np
import pytest

from sdp.data.robomimic import read_demos, write_demos
from sdp.data.types import DatasetError, DemoSet, Episode
from sdp.data.validate import validate_file

CAMS = ("agentview_image", "robot0_eye_in_hand_image")


def _episode(t: int, size: int = 8, seed: int = 0) -> Episode:
    rng = np.random.default_rng(seed)
    return Episode(
        obs={"object": rng.normal(size=(t, 3)).astype(np.float32)},
        actions=rng.uniform(-1, 1, size=(t, 7)).astype(np.float32),
        states=rng.normal(size=(t, 9)),
        images={k: rng.integers(0, 256, size=(t, size, size, 3), dtype=np.uint8) for k in CAMS},
        model_file=f"<mujoco model='m{seed}'/>",
    )


@pytest.fixture
def demos() -> DemoSet:
    return DemoSet(episodes=[_episode(4 + i, seed=i) for i in range(3)], env_args={"env_name": "Lift"})


@pytest.fixture
def image_file(tmp_path, demos):
    path = tmp_path / "images.hdf5"
    write_demos(path, demos)
    return path


def test_frames_round_trip_chunked_and_compressed(image_file, demos):
    with h5py.File(image_file) as f:
        ds = f["data/demo_1/obs/agentview_image"]
        assert ds.dtype == np.uint8 and ds.shape == (5, 8, 8, 3)
        assert ds.chunks == (1, 8, 8, 3) and ds.compression == "gzip"
        assert f["data/demo_1"].attrs["model_file"] == "<mujoco model='m1'/>"
    back = read_demos(image_file, images="read")
    assert back.image_shapes == {k: (8, 8, 3) for k in CAMS} and back.obs_dims == {"object": 3}
    for a, b in zip(back.episodes, demos.episodes, strict=True):
        assert set(a.images) == set(CAMS) and a.model_file == b.model_file
        for k in CAMS:
            assert a.images[k].dtype == np.uint8
            np.testing.assert_array_equal(a.images[k], b.images[k])
    # by default frames are checked but not read; naming one camera reads that one only
    lazy = read_demos(image_file)
    assert lazy.image_shapes == back.image_shapes and all(not ep.images for ep in lazy.episodes)
    one = read_demos(image_file, obs_keys=["object", "agentview_image"])
    assert list(one.episodes[2].images) == ["agentview_image"] and list(one.episodes[2].obs) == ["object"]
    np.testing.assert_array_equal(
        one.episodes[2].images["agentview_image"], demos.episodes[2].images[CAMS[0]]
    )
    assert validate_file(image_file)["image_shapes"] == {k: [8, 8, 3] for k in CAMS}


def _replace(f: h5py.File, path: str, data) -> None:
    del f[path]
    f.create_dataset(path, data=data)


def _frames(f, demo="demo_1", key="agentview_image"):
    return f[f"data/{demo}/obs/{key}"][()]


MALFORMED = [
    (
        "dtype",
        lambda f: _replace(f, "data/demo_1/obs/agentview_image", _frames(f).astype(np.float32)),
        "dtype float32",
    ),
    ("rank", lambda f: _replace(f, "data/demo_1/obs/agentview_image", _frames(f)[..., 0]), "rank 3"),
    (
        "channels",
        lambda f: _replace(f, "data/demo_1/obs/agentview_image", np.zeros((5, 8, 8, 4), np.uint8)),
        "4 channels",
    ),
    (
        "length",
        lambda f: _replace(f, "data/demo_1/obs/agentview_image", _frames(f)[:-1]),
        "4 frames but actions have 5",
    ),
    (
        "size",
        lambda f: _replace(f, "data/demo_1/obs/agentview_image", np.zeros((5, 8, 9, 3), np.uint8)),
        "(8, 9, 3) in demo_1",
    ),
]


@pytest.mark.parametrize(("case", "edit", "message"), MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_frames_are_refused_naming_the_key(image_file, case, edit, message):
    with h5py.File(image_file, "a") as f:
        edit(f)
    for kwargs in ({}, {"obs_keys": ["agentview_image"]}, {"images": "read"}):
        with pytest.raises(DatasetError, match=re.escape(message)) as err:
            read_demos(image_file, **kwargs)
        assert err.value.field == "data/demo_1/obs/agentview_image", kwargs
    if case == "dtype":  # the child-process validator says the same
        with pytest.raises(DatasetError, match="must be uint8") as err:
            validate_file(image_file)
        assert err.value.field == "data/demo_1/obs/agentview_image"


def test_a_camera_missing_from_one_demo_is_named(image_file):
    with h5py.File(image_file, "a") as f:
        del f["data/demo_2/obs/robot0_eye_in_hand_image"]
    with pytest.raises(DatasetError, match="different camera keys") as err:
        read_demos(image_file)
    assert err.value.field == "data/demo_2/obs"
    with pytest.raises(DatasetError, match="missing") as err:
        read_demos(image_file, obs_keys=["robot0_eye_in_hand_image"])
    assert err.value.field == "data/demo_2/obs/robot0_eye_in_hand_image"


def test_a_corrupt_frame_is_found_by_the_validator_scan(image_file):
    with h5py.File(image_file) as f:
        info = f["data/demo_0/obs/robot0_eye_in_hand_image"].id.get_chunk_info(2)
    with open(image_file, "r+b") as fh:  # overwrite frame 2's compressed bytes
        fh.seek(info.byte_offset)
        fh.write(b"\x00\xff" * (info.size // 2))
    assert read_demos(image_file).n_samples == 4 + 5 + 6  # "skip" reads no frame
    with pytest.raises(DatasetError, match="cannot be read") as err:
        validate_file(image_file)
    assert err.value.field == "data/demo_0/obs/robot0_eye_in_hand_image"


def test_frames_count_against_the_read_budget(image_file):
    frames = sum(t * 8 * 8 * 3 for t in (4, 5, 6)) * len(CAMS)
    small = read_demos(image_file).n_samples * (3 * 4 + 7 * 4 + 9 * 8 + 8 + 8) + 1_000  # low-dim + attrs
    read_demos(image_file, max_bytes=small)
    for mode in ("read", "scan"):
        with pytest.raises(DatasetError, match="budget") as err:
            read_demos(image_file, max_bytes=small + frames // 2, images=mode)
        assert err.value.field.endswith("_image")
    read_demos(image_file, max_bytes=small + frames, images="scan")


def test_write_refuses_frames_it_cannot_store(tmp_path):
    bad = _episode(4)
    bad.images["agentview_image"] = bad.images["agentview_image"].astype(np.int16)
    with pytest.raises(DatasetError, match="must be uint8") as err:
        write_demos(tmp_path / "x.hdf5", DemoSet(episodes=[bad]))
    assert err.value.field == "episodes[0].images.agentview_image"
    misplaced = _episode(4)
    misplaced.obs["agentview_image"] = misplaced.images.pop("agentview_image")
    with pytest.raises(DatasetError, match="Episode.images") as err:
        write_demos(tmp_path / "y.hdf5", DemoSet(episodes=[misplaced]))
    assert err.value.field == "episodes[0].obs.agentview_image"
