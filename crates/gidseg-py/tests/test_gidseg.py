"""The Python package against the real fixtures and the command line it wraps: every format
through numpy, predictions equal byte for byte to `gidseg predict`, scores equal to `gidseg eval
--json`, errors as exceptions, and the GIL released while the Rust code runs."""

import shutil
import threading
import time

import numpy as np
import pytest

import gidseg

# The raw ids semantic-kitti-6 writes its six classes as (learning_map_inv).
SIX = [40, 50, 10, 70, 30, 80]


def test_a_real_scan_reads_with_its_labels(scan):
    c = gidseg.read(scan)
    assert len(c) == 124478 and c.kind == "scan" and c.origin == (0.0, 0.0, 0.0)
    assert c.xyz.shape == (124478, 3) and c.xyz.dtype == np.float64
    assert c.intensity.dtype == np.float32 and c.labels.dtype == np.uint32
    raw = np.fromfile(scan, dtype=np.float32).reshape(-1, 4)
    assert np.array_equal(c.xyz, raw[:, :3].astype(np.float64)) and np.array_equal(c.intensity, raw[:, 3])
    label_file = scan.parent.parent / "labels" / "000002.label"
    assert np.array_equal(c.labels, np.fromfile(label_file, dtype=np.uint32))
    assert c.rgb is None and c.returns is None


@pytest.mark.parametrize("ext", [".bin", ".txt", ".las", ".laz", ".ply"])
def test_every_format_round_trips_through_numpy(scan, tmp_path, ext):
    c = gidseg.read(scan)
    rng = np.random.default_rng(0)
    labels = rng.choice(np.array(SIX, dtype=np.uint32), len(c))
    path = tmp_path / f"cloud{ext}"
    gidseg.write(path, c, labels=labels)
    back = gidseg.read(path)
    assert len(back) == len(c)
    # LAS stores millimetres; the others float32 or float64 coordinates.
    tol = 1e-3 if ext in (".las", ".laz") else 1e-4
    assert np.abs(back.xyz - c.xyz).max() <= tol
    if ext == ".bin":
        assert np.array_equal(back.intensity, c.intensity)
        # A .bin holds no labels: they go into a .label beside it.
        gidseg.write(tmp_path / "cloud.label", c, labels=labels)
        assert np.array_equal(gidseg.read(path, labels=tmp_path / "cloud.label").labels, labels)
    else:
        assert np.abs(back.intensity - c.intensity).max() < 1e-2
        if ext == ".txt":
            # Semantic3D keeps its labels in the .labels beside the cloud.
            gidseg.write(tmp_path / "cloud.labels", c, labels=labels)
            back = gidseg.read(path)
        assert np.array_equal(back.labels, labels)


def test_an_airborne_tile_keeps_its_origin_colour_and_returns(tile, tmp_path):
    c = gidseg.read(tile)
    assert len(c) == 73355 and c.kind == "tile"
    assert c.origin[0] > 7e5 and c.origin[1] > 6e6
    assert c.rgb.shape == (73355, 3) and c.rgb.dtype == np.uint8
    assert c.returns.shape == (73355, 2) and c.nir.shape == (73355,)
    counts = dict(zip(*np.unique(c.labels, return_counts=True)))
    assert counts == {1: 1344, 2: 13881, 3: 187, 4: 1190, 5: 29514, 6: 27239}
    out = tmp_path / "copy.laz"
    gidseg.write(out, c)
    back = gidseg.read(out)
    assert back.origin == c.origin and np.abs(back.xyz - c.xyz).max() <= 1e-3
    assert np.array_equal(back.labels, c.labels) and np.array_equal(back.rgb, c.rgb)
    assert np.array_equal(back.nir, c.nir) and np.array_equal(back.returns, c.returns)
    # A copy of the source keeps every field but the labels.
    labels = np.where(c.labels == 6, 5, c.labels).astype(np.uint32)
    gidseg.write(tmp_path / "like.laz", c, labels=labels, like=tile)
    back = gidseg.read(tmp_path / "like.laz")
    assert np.array_equal(back.labels, labels) and np.array_equal(back.returns, c.returns)
    assert np.array_equal(back.nir, c.nir) and np.array_equal(back.xyz, c.xyz)
    # A cloud made from arrays picks the same corner as the reader.
    assert gidseg.Cloud(c.xyz).origin == c.origin


def test_predict_equals_the_command_line_byte_for_byte(model, checkpoint, scan, cli, tmp_path):
    # A scan outside its sequence layout is predicted alone, as the arrays are.
    lone = tmp_path / "lone" / scan.name
    lone.parent.mkdir()
    shutil.copy(scan, lone)
    cli("predict", "--checkpoint", checkpoint, "--input", lone, "--out", tmp_path / "p")
    want = np.fromfile(tmp_path / "p" / "000002.label", dtype=np.uint32)
    c = gidseg.read(scan)
    got = model.predict(c.xyz, intensity=c.intensity)
    assert got.dtype == np.uint32 and np.array_equal(got, want)
    assert set(np.unique(got)) <= set(SIX) and len(np.unique(got)) >= 2
    assert np.array_equal(model.predict(c), want)
    # A scan inside its layout: predict_file accumulates it with its neighbours, as the CLI does.
    cli("predict", "--checkpoint", checkpoint, "--input", scan, "--out", tmp_path / "q")
    want = np.fromfile(tmp_path / "q" / "sequences" / "00" / "predictions" / "000002.label", dtype=np.uint32)
    assert np.array_equal(model.predict_file(scan), want)


def test_a_georeferenced_tile_predicts_as_the_command_line(model, checkpoint, tile, cli, tmp_path):
    cli("predict", "--checkpoint", checkpoint, "--input", tile, "--out", tmp_path, "--format", "ply")
    want = gidseg.read(tmp_path / (tile.stem + ".ply")).labels
    c = gidseg.read(tile)
    assert np.array_equal(model.predict(c.xyz, intensity=c.intensity), want)


def test_evaluate_equals_gidseg_eval_json(model, checkpoint, scan, cli, tmp_path):
    c = gidseg.read(scan)
    pred = model.predict(c)
    gidseg.write(tmp_path / "pred.label", c, labels=pred)
    gt = scan.parent.parent / "labels" / "000002.label"
    want = cli.json("eval", "--pred", tmp_path / "pred.label", "--gt", gt, "--schema", "semantic-kitti-6")
    got = gidseg.evaluate(pred, c.labels)
    assert got == want
    assert 0.0 < got["miou"] <= 1.0 and got["schema"] == "semantic-kitti-6"
    # A hand-made case: two of three scored points right.
    r = gidseg.evaluate([40, 40, 10, 0], [40, 10, 10, 40])
    assert r["scored"] == 3 and r["predicted_ignored"] == 1 and abs(r["oa"] - 2 / 3) < 1e-12


def test_probabilities_are_each_points_softmax(model, scan):
    c = gidseg.read(scan)
    labels, prob = model.predict(c, probabilities=True)
    assert prob.shape == (len(c), 6) and prob.dtype == np.float32
    assert np.allclose(prob.sum(axis=1), 1.0, atol=1e-4)
    assert np.array_equal(np.array(SIX, dtype=np.uint32)[prob.argmax(axis=1)], labels)
    assert np.array_equal(labels, model.predict(c))
    assert model.classes == ["ground", "structure", "vehicle", "nature", "human", "object"]


def test_schemas_name_classes_colours_and_maps():
    s = gidseg.schema("semantic-kitti-6")
    assert s["classes"] == ["ground", "structure", "vehicle", "nature", "human", "object"]
    assert s["learning_map_inv"] == SIX and len(s["colors"]) == 6
    assert all(len(c) == 3 and all(isinstance(v, int) and 0 <= v <= 255 for v in c) for c in s["colors"])
    assert s["learning_map"][40] == 0 and s["learning_map"][0] is None
    assert "asprs" in gidseg.schemas()


def test_bad_input_raises_the_right_exception_with_the_rust_message(model, scan, tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.bin"):
        gidseg.read(tmp_path / "nope.bin")
    (tmp_path / "cloud.xyz").write_text("1 2 3\n")
    with pytest.raises(gidseg.GidsegError, match=r"cloud\.xyz.*unknown point-cloud format"):
        gidseg.read(tmp_path / "cloud.xyz")
    cut = tmp_path / "cut.bin"
    cut.write_bytes(scan.read_bytes()[:1001])
    with pytest.raises(gidseg.GidsegError, match="cut.bin"):
        gidseg.read(cut)
    (tmp_path / "not.safetensors").write_bytes(b"garbage")
    with pytest.raises(gidseg.GidsegError, match="not.safetensors"):
        gidseg.Model.load(tmp_path / "not.safetensors")
    with pytest.raises(ValueError, match=r"xyz: shape"):
        model.predict(np.zeros((10, 2)))
    with pytest.raises(ValueError, match="intensity: 3 values for 10 points"):
        model.predict(np.zeros((10, 3)), intensity=np.zeros(3))
    with pytest.raises(ValueError, match="coverage"):
        model.predict(np.zeros((10, 3)), coverage="most")
    with pytest.raises(gidseg.GidsegError, match="3 .*4|4 .*3"):
        gidseg.evaluate([40, 40, 40], [40, 40, 40, 40])
    with pytest.raises(gidseg.GidsegError, match="no-such-schema"):
        gidseg.schema("no-such-schema")
    with pytest.raises(ValueError, match="labels: 5 values for 124478 points"):
        gidseg.write(tmp_path / "x.label", gidseg.read(scan), labels=np.zeros(5, dtype=np.uint32))


def test_two_predictions_run_in_parallel_threads(model, scan):
    c = gidseg.read(scan)
    want = model.predict(c)
    started, results, spans = threading.Event(), {}, {}

    def run(name):
        if name == "b":
            started.wait()
        else:
            started.set()
        t0 = time.perf_counter()
        results[name] = model.predict(c)
        spans[name] = (t0, time.perf_counter())

    threads = [threading.Thread(target=run, args=(n,)) for n in ("a", "b")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert np.array_equal(results["a"], want) and np.array_equal(results["b"], want)
    # B began while A's prediction was still running: A had released the GIL.
    assert spans["b"][0] < spans["a"][1], spans

    # A Python thread keeps counting during a prediction.
    count, done = [0], threading.Event()

    def counter():
        while not done.is_set():
            count[0] += 1

    t = threading.Thread(target=counter)
    t.start()
    before = count[0]
    model.predict(c)
    during = count[0] - before
    done.set()
    t.join()
    assert during > 1000, during
