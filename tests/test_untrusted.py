"""Files from elsewhere: a checkpoint never runs code, names stay inside their folder, sizes a header
claims are checked against the bytes present, recipes are data. Each case: one clear line, exit 2."""

from __future__ import annotations

import json
import shutil
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from farsight_data.cli import main
from farsight_data.errors import FarsightError

SIZE = ["--width", "64", "--height", "48"]


def _run(args):
    result = CliRunner().invoke(main, args, catch_exceptions=False)
    lines = [line for line in result.output.strip().splitlines() if line]
    return result.exit_code, lines


def _failed(code, lines, *needles):
    assert code == 2, lines
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    for n in needles:
        assert n in lines[0], (n, lines[0])


class _Payload:
    """Pickles as a call that creates `marker`: what a hostile checkpoint does when it is loaded."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


@pytest.fixture(scope="module")
def trained_run(tiny_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "cnn"
    code, lines = _run(
        ["train", "--model", "cnn", "--data", str(tiny_dataset), "--out", str(out)]
        + SIZE
        + ["--max-steps", "2"]
    )
    assert code == 0, lines
    return out


def test_a_hostile_checkpoint_is_refused_by_eval_and_resume(trained_run, tiny_dataset, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    marker = tmp_path / "marker"
    good = torch.load(run / "checkpoint.pt", weights_only=True)
    torch.save({**good, "model": _Payload(marker)}, run / "checkpoint.pt")
    # the payload really runs when loaded the old way: the refusals below are what stop it
    torch.load(run / "checkpoint.pt", weights_only=False)
    assert marker.exists()
    marker.unlink()

    code, lines = _run(
        ["eval", "--run", str(run), "--data", str(tiny_dataset), "--out", str(tmp_path / "rep")]
    )
    _failed(code, lines, "checkpoint.pt", "not a plain checkpoint")
    assert not marker.exists() and not (tmp_path / "rep" / "metrics.json").exists()
    args = ["train", "--model", "cnn", "--data", str(tiny_dataset), "--out", str(run), "--resume"]
    code, lines = _run(args + SIZE + ["--max-steps", "3"])
    _failed(code, lines, "checkpoint.pt", "not a plain checkpoint")
    assert not marker.exists()


def test_an_old_checkpoint_is_refused_until_converted(trained_run, tiny_dataset, tmp_path):
    from farsight_data.models import checkpoint

    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    del state["format"]
    torch.save(state, run / "checkpoint.pt")
    report = tmp_path / "rep"
    code, lines = _run(["eval", "--run", str(run), "--data", str(tiny_dataset), "--out", str(report)])
    _failed(code, lines, "python -m farsight_data.models.checkpoint --trust")
    assert checkpoint.main(["--trust", str(run / "checkpoint.pt")]) == 0
    code, lines = _run(["eval", "--run", str(run), "--data", str(tiny_dataset), "--out", str(report)])
    assert code == 0, lines
    after = torch.load(run / "checkpoint.pt", weights_only=True)
    assert after["format"] == checkpoint.CHECKPOINT_FORMAT
    assert all(torch.equal(after["model"][k], state["model"][k]) for k in state["model"])


def test_seeds_frame_outside_the_frames_folder_is_refused(tmp_path):
    for frame in ("../../etc/passwd", "/etc/passwd", "https://example.com/f.jpg"):
        path = tmp_path / "seeds.toml"
        lines = ['city = "x"']
        for name, lat in (("a", 47.0), ("b", 47.001)):
            lines += ["[[seeds]]", f'name = "{name}"', f"lat = {lat}", "lon = 8.0", f'frame = "{frame}"']
        path.write_text("\n".join(lines) + "\n")
        code, out = _run(["check-seeds", str(path)])
        _failed(code, out, "seeds.toml", repr(frame))


def _glb(json_doc: dict, declared: int | None = None) -> bytes:
    body = json.dumps(json_doc).encode()
    body += b" " * (-len(body) % 4)
    chunk = struct.pack("<II", len(body), 0x4E4F534A) + body
    length = 12 + len(chunk)
    return struct.pack("<4sII", b"glTF", 2, declared or length) + chunk


def _city_with_mesh(tiny_city: Path, tmp_path: Path, name: str, data: bytes) -> Path:
    city = tmp_path / "city"
    shutil.copytree(tiny_city, city)
    (city / "mesh.glb").unlink()
    (city / name).write_bytes(data)
    info = json.loads((city / "city.json").read_text())
    info["mesh"] = name
    (city / "city.json").write_text(json.dumps(info))
    return city


def test_a_glb_that_claims_more_bytes_than_it_has_fails_fast(tiny_city, tmp_path):
    import resource

    from farsight_data.untrusted import read_glb_json

    data = _glb({"asset": {"version": "2.0"}}, declared=(1 << 32) - 4)
    city = _city_with_mesh(tiny_city, tmp_path, "mesh.glb", data)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    code, lines = _run(["render-trajectory", "--city", str(city), "--all", "--out", str(tmp_path / "ds")])
    _failed(code, lines, "mesh.glb", "declares 4294967292 bytes", "truncated")
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 200_000  # kB: nothing allocated
    # a chunk that claims more than the file
    body = json.dumps({"asset": {"version": "2.0"}}).encode()
    body += b" " * (-len(body) % 4)
    bad = struct.pack("<II", len(body), 0x4E4F534A) + body + struct.pack("<II", 1 << 30, 0x004E4942)
    bad = struct.pack("<4sII", b"glTF", 2, 12 + len(bad)) + bad
    (tmp_path / "chunk.glb").write_bytes(bad)
    with pytest.raises(FarsightError, match="a chunk declares 1073741824 bytes"):
        read_glb_json(tmp_path / "chunk.glb")


@pytest.mark.parametrize(
    "uri, needle",
    [
        ("http://example.com/t.png", "is a URL"),
        ("https://example.com/t.png", "is a URL"),
        ("../outside.png", "outside its folder"),
        ("/etc/passwd", "outside its folder"),
        ("link.png", "symlink that leads outside"),
    ],
)
def test_gltf_texture_uris_stay_beside_the_mesh(tiny_city, tmp_path, uri, needle):
    (tmp_path / "outside.png").write_bytes(b"x")
    doc = {"asset": {"version": "2.0"}, "images": [{"uri": uri}]}
    city = _city_with_mesh(tiny_city, tmp_path, "mesh.gltf", json.dumps(doc).encode())
    (city / "link.png").symlink_to(tmp_path / "outside.png")
    code, lines = _run(["render-trajectory", "--city", str(city), "--all", "--out", str(tmp_path / "ds")])
    _failed(code, lines, "images[0].uri", needle)
    assert not (tmp_path / "ds" / "dataset.json").exists()


def test_city_json_mesh_outside_the_city_is_refused(tiny_city, tmp_path):
    city = tmp_path / "city"
    shutil.copytree(tiny_city, city)
    info = json.loads((city / "city.json").read_text())
    info["mesh"] = "../elsewhere/mesh.glb"
    (city / "city.json").write_text(json.dumps(info))
    code, lines = _run(["render-trajectory", "--city", str(city), "--all", "--out", str(tmp_path / "ds")])
    _failed(code, lines, "field 'mesh'", "outside its folder")


def _copy_dataset(tiny_dataset: Path, tmp_path: Path) -> Path:
    ds = tmp_path / "ds"
    shutil.copytree(tiny_dataset, ds)
    return ds


@pytest.mark.parametrize("name", ["../outside.tar", "/etc/passwd", "http://example.com/a.tar"])
def test_dataset_json_shard_names_stay_inside(tiny_dataset, tmp_path, name):
    ds = _copy_dataset(tiny_dataset, tmp_path)
    info = json.loads((ds / "dataset.json").read_text())
    info["shards"][0]["file"] = name
    (ds / "dataset.json").write_text(json.dumps(info))
    code, lines = _run(["inspect", str(ds)])
    _failed(code, lines, "dataset.json", repr(name))


def test_a_tar_member_larger_than_its_shard_is_refused(tiny_dataset, tmp_path):
    from farsight_data.dataset import DatasetReader

    ds = _copy_dataset(tiny_dataset, tmp_path)
    shard = DatasetReader(ds).shard_paths[0]
    data = bytearray(shard.read_bytes())
    # the first member's header: size field at bytes 124..136 (octal), checksum at 148..156
    data[124:136] = b"%011o\0" % (1 << 32)
    data[148:156] = b" " * 8
    data[148:156] = b"%06o\0 " % (sum(data[:512]))
    shard.write_bytes(bytes(data))
    with pytest.raises(FarsightError, match="beyond the end of the shard"):
        list(DatasetReader(ds))


def _png_header(width: int, height: int) -> bytes:
    """A PNG whose header declares width x height greyscale pixels and whose data is one empty row."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\0"))
        + chunk(b"IEND", b"")
    )


@pytest.mark.parametrize(
    "width, height, needle",
    [(100_000, 100_000, "10000000000 pixels"), (12_000, 10_001, "12000x10001 image")],
)
def test_image_decompression_bombs_are_refused(tiny_dataset, tmp_path, width, height, needle):
    """Pillow refuses the first itself; the second is under Pillow's limit and over ours."""
    from farsight_data.dataset import DatasetReader
    from farsight_data.dataset.shards import read_shard_members, shard_bytes

    ds = _copy_dataset(tiny_dataset, tmp_path)
    shard = DatasetReader(ds).shard_paths[0]
    samples = list(read_shard_members(shard))
    samples[0][1]["sem.png"] = _png_header(width, height)
    shard.write_bytes(shard_bytes(samples))
    with pytest.raises(FarsightError, match=f"sem.png: .*{needle}.*decompression bomb"):
        list(DatasetReader(ds))


def test_exr_with_an_absurd_data_window_is_refused():
    from farsight_data.dataset.exr import decode_depth_exr, encode_depth_exr

    data = bytearray(encode_depth_exr(np.ones((4, 4), np.float32)))
    at = data.index(b"dataWindow\0box2i\0") + len(b"dataWindow\0box2i\0") + 4
    data[at : at + 16] = struct.pack("<iiii", 0, 0, 99_999, 99_999)
    with pytest.raises(FarsightError, match="100000x100000 image.*decompression bomb"):
        decode_depth_exr(bytes(data))


@pytest.mark.parametrize(
    "field, value",
    [("name", "../../escape"), ("cities_name", "../x"), ("run", "a/b")],
)
def test_recipe_names_stay_under_the_workdir(tmp_path, field, value):
    from farsight_data.pipeline import load_recipe

    city = value if field == "cities_name" else "c1"
    run = f'run = "{value}"\n' if field == "run" else ""
    name = value if field == "name" else "r"
    path = tmp_path / "r.toml"
    path.write_text(
        f'name = "{name}"\n[[cities]]\nname = "{city}"\n[cities.procedural]\nstyle = "highrise"\n'
        f'[[models]]\nmodel = "cnn"\n{run}'
    )
    with pytest.raises(FarsightError, match="a plain name"):
        load_recipe(path)


def test_no_input_field_is_run_as_code():
    """No eval, exec or import of a string from an input: the only dynamic imports are the model
    registry's own fixed list of modules and the CLI's fixed table of config modules."""
    import ast

    root = Path(__file__).resolve().parents[1] / "farsight_data"
    calls = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.Call):
                continue
            f = node.func
            # builtins by bare name (model.eval() and re.compile are not these); import_module by either
            bare = isinstance(f, ast.Name) and f.id in ("eval", "exec", "compile", "__import__")
            module = (f.id if isinstance(f, ast.Name) else getattr(f, "attr", "")) == "import_module"
            if bare or module:
                name = f.id if isinstance(f, ast.Name) else f.attr
                calls.append((path.relative_to(root).as_posix(), name, ast.unparse(node.args[0])))
    assert calls == [
        ("cli.py", "import_module", "f'farsight_data.{_CONFIG_MODULES[cls]}'"),
        ("models/__init__.py", "import_module", "f'{__name__}.{m}'"),
    ], calls
    source = (root / "models" / "__init__.py").read_text()
    assert "_MODULES = (" in source  # the names imported are a literal tuple in the code
    assert "_CONFIG_MODULES = {" in (root / "cli.py").read_text()  # and a literal table there
