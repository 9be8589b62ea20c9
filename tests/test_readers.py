"""Our outputs through the readers users load them with: OpenCV, imageio, OpenEXR, webdataset (and a
PyTorch DataLoader with worker processes over it), Hugging Face datasets, trimesh and open3d.

Each reader must give exactly what DatasetReader gives: a reader that returns zeros (OpenCV on a
one-channel EXR named `Z`) fails here, not in a user's training run.
"""

from __future__ import annotations

import io
import json
import os
import tarfile

import numpy as np
import pytest

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")  # before cv2 is first imported


@pytest.fixture(scope="module")
def reference(tiny_dataset):
    """{key: Sample} of the tiny dataset as DatasetReader reads it."""
    from farsight_data.dataset import DatasetReader

    samples = {s.key: s for s in DatasetReader(tiny_dataset)}
    assert len(samples) >= 8 and all(s.range_m is None for s in samples.values())
    return samples


def _members(tiny_dataset):
    from farsight_data.dataset.shards import DatasetReader, read_shard_members

    for path in DatasetReader(tiny_dataset).shard_paths:
        yield from read_shard_members(path)


def test_samples_and_dataset_name_the_depth_channel(tiny_dataset, reference):
    import OpenEXR

    info = json.loads((tiny_dataset / "dataset.json").read_text())
    assert info["depth_channel"] == "Y"
    for key, members in _members(tiny_dataset):
        assert json.loads(members["json"])["depth_channel"] == "Y"
        with OpenEXR.File(io.BytesIO(members["depth.exr"]), separate_channels=True) as f:
            channels = f.channels()
            assert list(channels) == ["Y"]
            assert np.array_equal(channels["Y"].pixels, reference[key].depth_m)
    far = max(float(s.depth_m.max()) for s in reference.values())
    assert far > 100.0  # the comparison covers long-range depth, not only the street


def test_opencv_reads_depth_as_metres(tiny_dataset, reference, tmp_path):
    import cv2

    for key, members in _members(tiny_dataset):
        path = tmp_path / f"{key}.depth.exr"
        path.write_bytes(members["depth.exr"])
        depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.float32 and depth.shape == reference[key].depth_m.shape
        assert np.array_equal(depth, reference[key].depth_m), key
        from_bytes = cv2.imdecode(np.frombuffer(members["depth.exr"], np.uint8), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(from_bytes, reference[key].depth_m)
        labels = cv2.imread(str(path.with_name(f"{key}.sem.png")), cv2.IMREAD_UNCHANGED)
        assert labels is None  # only the EXR was written: the check above read the EXR itself


def test_opencv_reads_the_range_exr(tiny_city, tmp_path):
    import cv2

    from farsight_data.dataset import DatasetReader
    from farsight_data.render.render_trajectory import Execution, RenderTrajectoryConfig, render_trajectories

    out = tmp_path / "ranged"
    config = RenderTrajectoryConfig(samples_per_shard=4, seed=1, write_range=True)
    render_trajectories(tiny_city, out, None, config, progress=False, execution=Execution(workers=1))
    sample = next(iter(DatasetReader(out)))
    assert sample.range_m is not None and (sample.range_m >= sample.depth_m).all()
    _, members = next(_members(out))
    decoded = cv2.imdecode(np.frombuffer(members["range.exr"], np.uint8), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(decoded, sample.range_m)


def test_imageio_reads_depth_as_metres(tiny_dataset, reference, tmp_path):
    import imageio.v3 as iio

    key, members = next(_members(tiny_dataset))
    path = tmp_path / f"{key}.depth.exr"
    path.write_bytes(members["depth.exr"])
    # imageio with no plugin named converts any EXR to 8-bit RGB; its pyav (FFmpeg) plugin without a
    # pixel format, and its opencv plugin unchanged, give the floats
    via_pyav = iio.imread(path, plugin="pyav", format=None)
    assert via_pyav.dtype == np.float32 and np.array_equal(via_pyav[0], reference[key].depth_m)
    import cv2

    via_opencv = iio.imread(path, plugin="opencv", flags=cv2.IMREAD_UNCHANGED)
    assert np.array_equal(via_opencv, reference[key].depth_m)


def test_webdataset_decoder_and_dataloader_workers(tiny_dataset, reference):
    import torch
    import webdataset as wds

    from farsight_data.dataset import DatasetReader, wds_decode

    urls = [str(p) for p in DatasetReader(tiny_dataset).shard_paths]
    seen = 0
    for sample in wds.WebDataset(urls, shardshuffle=False).decode(wds_decode):
        ref = reference[sample["__key__"]]
        assert sample["depth.exr"].dtype == np.float32
        assert np.array_equal(sample["depth.exr"], ref.depth_m)
        assert sample["sem.png"].dtype == np.uint8 and np.array_equal(sample["sem.png"], ref.semantics)
        assert np.array_equal(sample["rgb.png"], ref.rgb)
        assert sample["json"] == ref.meta
        seen += 1
    assert seen == len(reference)

    ds = (
        wds.WebDataset(urls, shardshuffle=False, workersplitter=wds.split_by_worker)
        .decode(wds_decode)
        .to_tuple("__key__", "depth.exr", "sem.png")
    )
    loader = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=2)
    batched = 0
    for keys, depth, labels in loader:
        assert depth.dtype == torch.float32 and labels.dtype == torch.uint8
        for k, d, lab in zip(keys, depth.numpy(), labels.numpy(), strict=True):
            assert np.array_equal(d, reference[k].depth_m) and np.array_equal(lab, reference[k].semantics)
            batched += 1
    assert batched == len(reference)  # each shard went to one worker, none twice


def test_wds_decode_leaves_other_members_to_the_next_handler():
    from farsight_data.dataset import wds_decode

    assert wds_decode(".txt", b"hello") is None
    assert wds_decode(".cls", b"3") is None
    assert wds_decode(".json", b'{"a": 1}') == {"a": 1} == wds_decode("json", b'{"a": 1}')


def test_hugging_face_datasets_loads_the_shards_offline(tiny_dataset, reference, tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    import datasets

    from farsight_data.dataset import decode_depth_exr

    files = sorted(str(p) for p in (tiny_dataset / "shards").glob("*.tar"))
    hf = datasets.load_dataset(
        "webdataset", data_files={"train": files}, split="train", cache_dir=str(tmp_path / "cache")
    )
    assert len(hf) == len(reference)
    for row in hf:
        ref = reference[row["__key__"]]
        assert np.array_equal(decode_depth_exr(row["depth.exr"]), ref.depth_m)
        assert np.array_equal(np.array(row["sem.png"]), ref.semantics)
        assert np.array_equal(np.array(row["rgb.png"]), ref.rgb)


def test_an_old_dataset_with_channel_z_still_reads(tiny_dataset, reference, tmp_path):
    """Rewrite the dataset as datasets were written before `depth_channel`: EXR channel `Z`, json
    without the field. DatasetReader must return the same depth."""
    import shutil

    from farsight_data.dataset import DatasetReader
    from farsight_data.dataset.exr import encode_depth_exr
    from farsight_data.dataset.shards import read_shard_members, shard_bytes

    old = tmp_path / "old"
    shutil.copytree(tiny_dataset, old)
    for path in DatasetReader(old).shard_paths:
        samples = []
        for key, members in read_shard_members(path):
            meta = json.loads(members["json"])
            del meta["depth_channel"]
            members["json"] = json.dumps(meta, sort_keys=True).encode()
            members["depth.exr"] = encode_depth_exr(reference[key].depth_m, channel="Z")
            samples.append((key, members))
        path.write_bytes(shard_bytes(samples))
    with tarfile.open(DatasetReader(old).shard_paths[0]) as tar:
        first_json = next(m for m in tar.getmembers() if m.name.endswith(".json"))
        assert b'"depth_channel"' not in tar.extractfile(first_json).read()
    for sample in DatasetReader(old):
        assert np.array_equal(sample.depth_m, reference[sample.key].depth_m)
        assert sample.depth_m.max() > 0


def test_city_mesh_opens_in_trimesh_and_open3d_with_textures(tiny_city):
    import open3d as o3d
    import trimesh

    scene = trimesh.load(tiny_city / "mesh.glb")
    textured = [g for g in scene.geometry.values() if getattr(g.visual, "material", None) is not None]
    assert any(getattr(g.visual.material, "baseColorTexture", None) is not None for g in textured)
    mesh = o3d.io.read_triangle_mesh(str(tiny_city / "mesh.glb"), enable_post_processing=True)
    assert mesh.has_textures() and mesh.has_triangle_uvs()
    assert len(mesh.triangles) == sum(len(g.faces) for g in scene.dump())
    assert np.allclose(mesh.get_min_bound(), scene.bounds[0], atol=1e-3)
    assert np.allclose(mesh.get_max_bound(), scene.bounds[1], atol=1e-3)
    texture = np.asarray(mesh.textures[0])
    assert texture.ndim == 3 and texture.std() > 0  # real pixels, not a blank placeholder


def test_a_samples_images_decode_to_the_arrays_it_was_given():
    """The PNG members are lossless, in RGB order (not OpenCV's BGR), and the same bytes each time."""
    from PIL import Image

    from farsight_data.dataset.exr import decode_depth_exr
    from farsight_data.dataset.shards import encode_sample

    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    rgb[:24, :, 0], rgb[:24, :, 1:] = 255, 0  # a red band: a channel swap shows
    depth = rng.uniform(0.1, 1000.0, (48, 64)).astype(np.float32)
    sem = rng.integers(0, 6, (48, 64), dtype=np.uint8)
    members = encode_sample(rgb, depth, sem, {"key": "k"})
    assert np.array_equal(np.asarray(Image.open(io.BytesIO(members["rgb.png"]))), rgb)
    decoded_sem = Image.open(io.BytesIO(members["sem.png"]))
    assert decoded_sem.mode == "L" and np.array_equal(np.asarray(decoded_sem), sem)
    assert np.array_equal(decode_depth_exr(members["depth.exr"]), depth)
    assert encode_sample(rgb, depth, sem, {"key": "k"}) == members
