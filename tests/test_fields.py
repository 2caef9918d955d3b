"""Field sources: the raster's cells, windows and refusals; the procedural generators."""

import numpy as np
import pytest

from belief_service.core.field import Environment, GaussianField, grid_points
from belief_service.core.raster import MAX_CELLS, FieldError, RasterField, bilinear, read_raster
from belief_service.core.scenario import Scenario
from belief_service.core.sources import Raster


def save(tmp_path, name, arr):
    path = tmp_path / name
    np.save(path, arr)
    return path


def raster_scenario(path, **kw) -> Scenario:
    return Scenario(field=Raster(path=str(path), **kw))


def test_bilinear_reproduces_the_cells_at_their_centres_and_interpolates_between():
    rng = np.random.default_rng(0)
    cells = rng.normal(size=(5, 7))
    h, w = cells.shape
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    centres = np.column_stack([cols.ravel(), (h - 1 - rows).ravel()]).astype(float)
    assert np.array_equal(bilinear(cells, centres), cells.ravel())
    # halfway between two cells of a row, and in the middle of four
    assert bilinear(cells, np.array([[2.5, h - 1.0]]))[0] == pytest.approx(
        0.5 * (cells[0, 2] + cells[0, 3]))
    assert bilinear(cells, np.array([[1.5, h - 1.5]]))[0] == pytest.approx(
        cells[0:2, 1:3].mean())
    # a quarter of the way: linear along one axis
    assert bilinear(cells, np.array([[4.25, 0.0]]))[0] == pytest.approx(
        0.75 * cells[h - 1, 4] + 0.25 * cells[h - 1, 5])


def test_identity_window_maps_the_unit_square_onto_the_cells(tmp_path):
    """No rotation, no mirror, the whole raster: grid point (i, j) of an n x n grid is cell
    (row n-1-j, column i), after the min-max normalisation."""
    n = 30
    cells = np.random.default_rng(1).uniform(10, 20, size=(n, n))
    path = save(tmp_path, "r.npy", cells)
    env = Environment.make(raster_scenario(path, rotate=False, flip=False), 0)
    truth = env.measure(env.grid).reshape(n, n)  # [x index, y index]
    expect = (cells - cells.min()) / np.ptp(cells)
    assert np.allclose(truth, expect[::-1].T, atol=1e-12)
    assert truth.min() == 0.0 and truth.max() == pytest.approx(1.0)


def test_window_rotation_and_mirror_are_drawn_per_seed(tmp_path):
    cells = np.random.default_rng(2).normal(size=(64, 64))
    path = save(tmp_path, "r.npy", cells)
    sc = raster_scenario(path, window=30.0)
    a, b, c = (Environment.make(sc, s).truth for s in (5, 5, 6))
    assert (a.angle, a.flip, tuple(a.centre)) == (b.angle, b.flip, tuple(b.centre))
    assert np.array_equal(a(grid_points(30)), b(grid_points(30)))
    assert a.angle != c.angle
    flips = {Environment.make(sc, s).truth.flip for s in range(20)}
    assert flips == {True, False}
    for s in range(20):  # the rotated window stays inside the cell centres
        t = Environment.make(sc, s).truth
        corners = t.cell_coords(np.array([[0, 0], [0, 1], [1, 0], [1, 1.0]]))
        assert corners.min() >= -1e-9 and corners.max() <= 63 + 1e-9
        g = t(grid_points(30))
        assert g.min() == pytest.approx(0.0, abs=1e-12) and g.max() == pytest.approx(1.0)
    # the start point and roadmap do not depend on the field source
    assert np.array_equal(Environment.make(sc, 5).start, Environment.make(Scenario(), 5).start)


def test_the_default_bumps_are_the_papers_field():
    env = Environment.make(Scenario(), 3)
    assert isinstance(env.truth, GaussianField)
    same = Environment.make(Scenario(field={"source": "bumps"}), 3)
    assert np.array_equal(env.truth.means, same.truth.means)
    three = Environment.make(Scenario(field={"source": "bumps", "peaks": [3, 3]}), 3)
    assert len(three.truth.means) == 3
    assert Scenario(field={"source": "bumps"}).model_dump()["field"]["peaks"] == [8, 12]
    assert "field" not in Scenario().model_dump()  # the paper's scenario dumps as before


@pytest.mark.parametrize("source", ["terrain", "plume"])
def test_procedural_sources_are_seeded_and_normalised(source):
    sc = Scenario(field={"source": source})
    grid = grid_points(30)
    a, b, c = (Environment.make(sc, s).measure(grid) for s in (11, 11, 12))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert a.max() == pytest.approx(1.0) and a.min() >= -1e-12
    assert np.isfinite(a).all()
    fine = Environment.make(sc, 11).measure(grid_points(97))  # smooth: no jumps between
    assert np.abs(np.diff(fine.reshape(97, 97), axis=0)).max() < 0.5


def test_plume_is_carried_downwind():
    env = Environment.make(Scenario(field={"source": "plume", "sources": [1, 1]}), 4)
    t = env.truth
    s, w = t.sources[0], t.wind
    down, up = t(np.array([s + 0.15 * w]))[0], t(np.array([s - 0.15 * w]))[0]
    assert down > 5 * up


def test_missing_file_is_refused(tmp_path):
    with pytest.raises(FieldError, match=f"{tmp_path}/none.npy: no such file"):
        read_raster(tmp_path / "none.npy")


@pytest.mark.parametrize("arr,problem", [
    (np.zeros((4, 5, 3)), "not 2-D"),
    (np.zeros(20), "not 2-D"),
    (np.full((8, 8), 3.0), "constant"),
    (np.ones((3, 30)), "too small"),
])
def test_arrays_that_cannot_be_a_field_are_refused(tmp_path, arr, problem):
    path = save(tmp_path, "bad.npy", arr)
    with pytest.raises(FieldError, match=problem) as e:
        read_raster(path)
    assert str(path) in str(e.value)


def test_nan_cells_are_refused_with_where(tmp_path):
    arr = np.random.default_rng(0).normal(size=(10, 10))
    arr[3, 7] = np.nan
    arr[5, 1] = np.inf
    path = save(tmp_path, "holes.npy", arr)
    with pytest.raises(FieldError, match=r"2 of 100 cells .* row 3, column 7"):
        read_raster(path)


def test_a_raster_above_the_cap_is_refused_before_it_is_read(tmp_path):
    side = int(np.sqrt(MAX_CELLS)) + 1
    path = tmp_path / "huge.npy"
    big = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=(side, side))
    del big  # a sparse file: the check reads only the header
    with pytest.raises(FieldError, match="above the cap"):
        read_raster(path)


def test_unreadable_and_foreign_files_are_refused(tmp_path):
    junk = tmp_path / "junk.npy"
    junk.write_bytes(b"not an array")
    with pytest.raises(FieldError, match="cannot read it"):
        read_raster(junk)
    other = tmp_path / "field.csv"
    other.write_text("1,2\n3,4\n")
    with pytest.raises(FieldError, match="unknown raster format"):
        read_raster(other)


def test_npz_members(tmp_path):
    a = np.random.default_rng(0).normal(size=(6, 6))
    one, two = tmp_path / "one.npz", tmp_path / "two.npz"
    np.savez(one, dem=a)
    np.savez(two, dem=a, slope=a * 2)
    assert np.array_equal(read_raster(one), a)
    assert np.array_equal(read_raster(two, key="slope"), 2 * a)
    with pytest.raises(FieldError, match="name one with key"):
        read_raster(two)
    with pytest.raises(FieldError, match="no array named 'x'"):
        read_raster(two, key="x")


def test_a_changed_file_is_refused_by_its_hash(tmp_path):
    path = save(tmp_path, "r.npy", np.random.default_rng(0).normal(size=(8, 8)))
    with pytest.raises(FieldError, match="changed since"):
        Environment.make(raster_scenario(path, sha256="0" * 64), 0)


def test_window_that_does_not_fit_is_refused(tmp_path):
    path = save(tmp_path, "r.npy", np.random.default_rng(0).normal(size=(20, 20)))
    with pytest.raises(FieldError, match="does not fit"):
        Environment.make(raster_scenario(path, window=19.0), 0)  # 19 > 19 / sqrt(2)
    Environment.make(raster_scenario(path, window=19.0, rotate=False), 0)


def test_geotiff_reads_its_band_and_refuses_nodata(tmp_path):
    rasterio = pytest.importorskip(
        "rasterio", reason="rasterio is absent: GeoTIFFs need the optional extra aid[geo]")
    from rasterio.transform import from_origin

    arr = np.random.default_rng(0).normal(size=(12, 10)).astype("float32")
    path = tmp_path / "dem.tif"
    with rasterio.open(path, "w", driver="GTiff", height=12, width=10, count=1,
                       dtype="float32", nodata=-9999.0,
                       transform=from_origin(0, 120, 10, 10)) as ds:
        ds.write(arr, 1)
    assert np.allclose(read_raster(path), arr)
    # a scenario in metres takes the window from the file's 10 m cells (UTM zone 31N)
    from belief_service.core.scenario_file import load

    with rasterio.open(path, "r+") as ds:
        ds.crs = "EPSG:32631"
    toml = tmp_path / "dem.toml"
    toml.write_text("extent = 60.0\nunits = 'm'\nbudget = 180.0\nspacing = 6.0\n"
                    "length_scale = 15.0\n[field]\nsource = 'raster'\npath = 'dem.tif'\n")
    assert load(toml)[0]["field"]["window"] == 6.0
    arr[2, 3] = -9999.0
    with rasterio.open(path, "r+") as ds:
        ds.write(arr, 1)
    with pytest.raises(FieldError, match="nodata"):
        read_raster(path)


def test_window_draw_is_independent_of_the_planner_streams(tmp_path):
    """RasterField.draw consumes only its own generator."""
    cells = np.random.default_rng(3).normal(size=(40, 40))
    rng = np.random.default_rng([7, 3])
    a = RasterField.draw(cells, rng, grid_points(30), 20.0)
    b = RasterField.draw(cells, np.random.default_rng([7, 3]), grid_points(30), 20.0)
    assert a.angle == b.angle and np.array_equal(a.centre, b.centre)
