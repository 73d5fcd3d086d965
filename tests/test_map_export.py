"""The map in robot formats: the occupancy grid read back as ROS map_server reads it puts a
known room's walls, floor and outside where they are; the GeoJSON is valid and round-trips."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from features import Pose2
from slam.io.map_export import (
    FREE,
    OCCUPIED,
    UNKNOWN,
    MapExportError,
    ScanKeeper,
    occupancy_grid,
    read_geojson,
    read_pgm,
)
from slam.io.outputs import write_run_outputs
from slam.line_slam import SlamConfig, build_line_slam
from slam.pipeline import run
from tests.test_estimators import MOUNT, noise_free


@pytest.fixture(scope="module")
def room_run(tmp_path_factory):
    """The noise-free 12 m x 6 m room (walls x = -2, 10 and y = -1, 5), mapped and written."""
    source = noise_free(60)
    slam = build_line_slam(SlamConfig(), source.pose0, source.T_robot_laser)
    keeper = ScanKeeper()
    result = run(source, slam, keeper)
    out = tmp_path_factory.mktemp("room")
    files = write_run_outputs(
        result,
        {},
        out,
        keeper.scans,
        source.T_robot_laser,
        returns=keeper.returns(result.estimate, source.T_robot_laser),
    )
    return result, keeper, source, out, files


def read_map_server(yaml_path):
    """The occupancy of each cell as map_server computes it (trinary mode, negate 0): p =
    (255 - pixel) / 255; occupied above occupied_thresh, free below free_thresh, else
    unknown. Returns (meta, occupancy rows with row 0 at the bottom)."""
    meta = yaml.safe_load(yaml_path.read_text())
    pixels = read_pgm(yaml_path.parent / meta["image"]).astype(float)
    p = (255.0 - pixels) / 255.0
    occ = np.full(p.shape, UNKNOWN)
    occ[p > meta["occupied_thresh"]] = OCCUPIED
    occ[p < meta["free_thresh"]] = FREE
    return meta, occ[::-1]  # the image's first row is the top of the map


def cell(meta, x, y):
    res, (x0, y0, _) = meta["resolution"], meta["origin"]
    return int(np.floor((y - y0) / res)), int(np.floor((x - x0) / res))


def test_the_grid_puts_the_room_where_it_is(room_run):
    _, _, _, out, files = room_run
    assert {"map.pgm", "map.yaml", "map.geojson", "map.png"} <= set(files)
    meta, occ = read_map_server(out / "map.yaml")
    assert meta["image"] == "map.pgm" and meta["negate"] == 0 and meta["resolution"] == 0.05
    assert meta["origin"][2] == 0.0
    # the walls, sampled away from the corners (half a cell in from the boundary, so that the
    # point falls in the cell the wall runs through)
    walls = [(np.linspace(-1.5, 9.5, 23), -1.0), (np.linspace(-1.5, 9.5, 23), 5.0)]
    for xs, y in walls:
        for x in xs:
            i, j = cell(meta, x, y)
            assert occ[i - 1 : i + 2, j].max() == OCCUPIED, (x, y)
    for y in np.linspace(-0.5, 4.5, 11):
        for x in (-2.0, 10.0):
            i, j = cell(meta, x, y)
            assert occ[i, j - 1 : j + 2].max() == OCCUPIED, (x, y)
    # the floor inside, away from the walls, is free; nothing outside is known
    for x in np.linspace(-1.0, 9.0, 11):
        for y in np.linspace(0.0, 4.0, 5):
            assert occ[cell(meta, x, y)] == FREE, (x, y)
    for x, y in ((-2.6, 2.0), (10.6, 2.0), (4.0, -1.6), (4.0, 5.6)):  # in the 1 m margin
        i, j = cell(meta, x, y)
        assert 0 <= i < occ.shape[0] and 0 <= j < occ.shape[1]
        assert occ[i, j] == UNKNOWN, (x, y)


def test_the_geojson_is_valid_and_round_trips(room_run):
    import geojson

    result, _, _, out, _ = room_run
    doc = geojson.loads((out / "map.geojson").read_text())
    assert doc.is_valid, doc.errors()
    assert len(doc["features"]) == len(result.landmarks) == 4  # each wall seen whole
    assert all(f["geometry"]["type"] == "LineString" for f in doc["features"])
    lines, covs, extents = read_geojson(out / "map.geojson")
    owner = result.wall_owner
    np.testing.assert_allclose(lines, result.landmarks[owner], atol=1e-12)
    np.testing.assert_allclose(covs, result.landmark_covs[owner], atol=1e-15)
    np.testing.assert_allclose(extents, result.wall_intervals, atol=1e-12)
    # the walls are the room's: each drawn wall within 1 cm of the true one it follows
    sides = {(0.0, 10.0), (0.0, -2.0), (np.pi / 2, 5.0), (np.pi / 2, -1.0)}
    for f in doc["features"]:
        (x0, y0), (x1, y1) = f["geometry"]["coordinates"]
        assert min(abs(x0 - 10), abs(x0 + 2), abs(y0 - 5), abs(y0 + 1)) < 0.01, sides
    # each LineString's end points lie on its line: x cos(alpha) + y sin(alpha) = d
    for f in doc["features"]:
        a, d = f["properties"]["alpha"], f["properties"]["d"]
        for x, y in f["geometry"]["coordinates"]:
            assert x * np.cos(a) + y * np.sin(a) == pytest.approx(d, abs=1e-9)


def test_returns_off_the_line_map_are_occupied_and_the_mount_is_used():
    """A scan from a laser mounted 0.2 m ahead sees a post at 2 m ahead of the laser, which is
    no landmark: its cell is occupied at 2.2 m ahead of the robot, the cells before it free."""
    bearings = np.array([-0.01, 0.0, 0.01])
    ranges = np.full(3, 2.0)
    grid = occupancy_grid(
        np.zeros((0, 2, 2)),
        np.zeros((1, 3)),
        [(0, bearings, ranges)],
        Pose2(0.2, 0.0, 0.0),
    )
    assert grid.cells[grid.cell_of(2.2, 0.0)] == OCCUPIED
    assert grid.cells[grid.cell_of(1.0, 0.0)] == FREE
    assert grid.cells[grid.cell_of(0.1, 0.0)] == UNKNOWN  # behind the laser


def test_impossible_grids_and_broken_files_are_refused(tmp_path):
    with pytest.raises(MapExportError):
        occupancy_grid(np.zeros((0, 2, 2)), np.zeros((1, 3)), [], MOUNT, 0.0)
    bad = tmp_path / "map.geojson"
    bad.write_text(json.dumps({"type": "FeatureCollection"}))
    with pytest.raises(MapExportError):
        read_geojson(bad)
    cut = tmp_path / "cut.pgm"
    cut.write_bytes(b"P5\n10 10\n255\n" + bytes(20))
    with pytest.raises(MapExportError, match="truncated"):
        read_pgm(cut)


def test_a_wall_no_return_backs_is_not_painted_across_space():
    """Two walls given to the grid: one where the scan's returns end (x = 3, y in [-1, 1]), and
    one drawn across the free space the beams crossed (y = 0, x in [0.5, 2.5]). The first is
    occupied, the second stays free: the grid paints only walls that returns back."""
    bearings = np.linspace(-0.3, 0.3, 61)
    ranges = 3.0 / np.cos(bearings)
    walls = np.array([[[3.0, -0.9], [3.0, 0.9]], [[0.5, 0.0], [2.5, 0.0]]])
    grid = occupancy_grid(walls, np.zeros((1, 3)), [(0, bearings, ranges)], Pose2(0.0, 0.0, 0.0))
    for y in np.linspace(-0.8, 0.8, 9):
        assert grid.cells[grid.cell_of(3.0 + 0.01, y)] == OCCUPIED or (
            grid.cells[grid.cell_of(3.0 - 0.01, y)] == OCCUPIED
        )
    for x in np.linspace(0.6, 2.4, 10):
        assert grid.cells[grid.cell_of(x, 0.0)] == FREE, x


def test_map_json_holds_each_landmarks_walls_and_local_form(room_run):
    result, _, _, out, _ = room_run
    doc = json.loads((out / "map.json").read_text())
    assert len(doc["landmarks"]) == 4
    for lm in doc["landmarks"]:
        a, d = lm["alpha"], lm["d"]
        n = np.array([np.cos(a), np.sin(a)])
        # the local form about the reference point is the same line
        la, ld = lm["local"]
        ref = np.array(lm["ref"])
        assert ld + np.array([np.cos(la), np.sin(la)]) @ ref == pytest.approx(
            d if abs(la - a) < 1 else -d, abs=1e-9
        )
        assert len(lm["segments"]) == 1
        for x, y in lm["segments"][0]:
            assert np.array([x, y]) @ n == pytest.approx(d, abs=1e-9)


def test_a_disk_that_fills_at_the_map_files_leaves_the_estimate_and_summary_whole(
    room_run, tmp_path, monkeypatch
):
    """The larger map files are written after the trajectory, map.json and summary.json: when
    writing the grid fails (a full disk), those are already written, and whole."""
    import json

    from slam.io import map_export

    result, keeper, source, _, _ = room_run

    def full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(map_export, "write_occupancy", full)
    with pytest.raises(OSError, match="No space left"):
        write_run_outputs(result, {"k": 1}, tmp_path, keeper.scans, source.T_robot_laser)
    assert json.loads((tmp_path / "summary.json").read_text()) == {"k": 1}
    assert len((tmp_path / "trajectory.tum").read_text().splitlines()) == len(result.stamps)
    assert (tmp_path / "map.json").exists() and not (tmp_path / "map.png").exists()


def test_a_grid_that_cannot_be_made_is_a_note_and_the_other_files_are_written(
    tmp_path, capsys, monkeypatch
):
    """A map whose grid cannot be made (walls a phantom mount put a million metres out): the
    run writes every other file, summary.json says why, and a note line says so."""
    import slam.io.map_export
    from slam.cli import main
    from slam.io.map_export import MapExportError

    def refuse(*args, **kwargs):
        raise MapExportError("the grid would be 27982274 x 19977116 cells")

    monkeypatch.setattr(slam.io.map_export, "occupancy_grid", refuse)
    out = tmp_path / "out"
    assert main(["run", "--steps", "5", "--out", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["lineslam: note: no map.pgm: the grid would be 27982274 x 19977116 cells"]
    summary = json.loads((out / "summary.json").read_text())
    assert "27982274" in summary["occupancy_grid_error"] and not (out / "map.pgm").exists()
    assert all((out / f).is_file() for f in ("trajectory.tum", "map.json", "map.geojson"))
