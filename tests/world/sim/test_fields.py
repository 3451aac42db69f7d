"""Weighting functions: modelled fields, measured files, and the errors for bad files."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import small_scenario

from agents.geometry import make_region
from protocol.config import load_scenario
from protocol.errors import FieldDataError
from world.sim.fields import build_field

UNIT = make_region([(0, 0), (1, 0), (1, 1), (0, 1)])
RECT = make_region([(0, 0), (2, 0), (2, 1), (0, 1)])


def field_of(*overrides: str, region=UNIT):
    return build_field(load_scenario(None, list(overrides)).field, region)


def test_the_default_light_field_peaks_at_one_near_the_lamps_with_a_positive_floor():
    phi = field_of()
    xs = np.linspace(0, 1, 201)
    grid = phi.on_grid(xs, xs)
    assert grid.max() == pytest.approx(1.0, abs=1e-3)
    assert grid.min() > 0.05
    iy, ix = np.unravel_index(grid.argmax(), grid.shape)
    assert np.hypot(xs[ix] - 0.15, xs[iy] - 0.15) < 0.1  # between the two lamps
    assert phi(np.array([[1.0, 1.0]]))[0] < 0.1  # the far corner is dim


def test_irradiance_follows_inverse_square_with_the_incidence_cosine():
    phi = field_of("field.lamps=[{position=[0.5,0.5],power=1.0}]", "field.lamp_height=0.25", "field.floor=0.05")
    r = 0.3
    expected_ratio = (0.25**2 / (r**2 + 0.25**2)) ** 1.5  # P h / (r^2 + h^2)^1.5 relative to r = 0
    v0, vr = phi(np.array([[0.5, 0.5], [0.8, 0.5]]))
    assert (vr - 0.05) / (v0 - 0.05) == pytest.approx(expected_ratio, rel=1e-9)


def test_mixture_field():
    phi = field_of("field.kind=mixture", "field.components=[{mean=[0.3,0.3],sigma=0.1,weight=2.0}]")
    assert phi(np.array([[0.3, 0.3]]))[0] == pytest.approx(1.0)
    assert phi(np.array([[1.0, 1.0]]))[0] == pytest.approx(0.05, abs=1e-6)


def test_raster_from_csv_npy_and_npz_rescaled_onto_q(tmp_path):
    grid = np.outer(np.linspace(1, 2, 5), np.linspace(1, 3, 4))  # rows = y, columns = x
    np.savetxt(tmp_path / "g.csv", grid, delimiter=",")
    np.save(tmp_path / "g.npy", grid)
    np.savez(tmp_path / "g.npz", v=grid, xc=np.array([0.0, 1, 2, 10]), yc=np.linspace(0, 1, 5))
    for name in ("g.csv", "g.npy"):
        phi = field_of("field.kind=raster", f"field.path='{tmp_path / name}'", region=RECT)
        # the grid's corners land on Q's corners; the maximum (2 * 3 = 6) at the top right
        assert phi(np.array([[2.0, 1.0]]))[0] == pytest.approx(1.0)
        assert phi(np.array([[0.0, 0.0]]))[0] == pytest.approx(0.05 + 0.95 / 6)
    phi = field_of(
        "field.kind=raster",
        f"field.path='{tmp_path / 'g.npz'}'",
        "field.npz_key=v",
        "field.npz_x_key=xc",
        "field.npz_y_key=yc",
    )
    # uneven x coordinates: x = 0.2 of Q is data x = 2, the third column, whose bottom value is 7/3
    assert phi(np.array([[0.2, 0.0]]))[0] == pytest.approx(0.05 + 0.95 * (7 / 3) / 6)


def test_samples_csv_with_filters(tmp_path):
    path = tmp_path / "s.csv"
    rows = ["x,y,value,kind"]
    for x in (0.0, 1.0):
        for y in (0.0, 1.0):
            rows.append(f"{x},{y},{1 + x + 2 * y},good")
            rows.append(f"{x},{y},1000,bad")
    rows.append("0.5,0.5,2.5,good")
    path.write_text("\n".join(rows))
    phi = field_of("field.kind=samples", f"field.path='{path}'", "field.select=['kind=good']")
    assert phi(np.array([[1.0, 1.0]]))[0] == pytest.approx(1.0)
    assert phi(np.array([[0.0, 0.0]]))[0] == pytest.approx(0.05 + 0.95 / 4)


@pytest.mark.parametrize(
    "content, overrides, message",
    [
        (None, ["field.kind=raster"], "field.path: expected a readable file"),
        ("a,b\nc,d\n", ["field.kind=raster"], "could not read g.csv as a numeric grid"),
        ("1,2\n3,nan\n", ["field.kind=raster"], "expected finite values, got 1 NaN or infinite"),
        ("1,2,3\n", ["field.kind=raster"], "expected a 2-D grid of at least 2 x 2, got shape (1, 3)"),
        ("0,0\n0,0\n", ["field.kind=raster"], "expected some positive values over Q"),
        (
            "x,y,value\n0,0,1\n1,1,2\n",
            ["field.kind=samples"],
            "expected at least 3 distinct sample points in g.csv, got 2",
        ),
        ("x,y\n0,0\n", ["field.kind=samples"], "expected a column 'value' in g.csv, got columns x, y"),
        ("x,y,value\n0,0,1\n1,0,two\n0,1,3\n", ["field.kind=samples"], "g.csv line 3: expected numbers in x, y, value"),
        ("x,y,value\n0,0,1\n0,0,2\n0,0,3\n", ["field.kind=samples"], "3 distinct sample points in g.csv, got 1"),
        ("x,y,value\n0,0,1\n1,1,2\n2,2,3\n", ["field.kind=samples"], "lie on one line: they span no area"),
        (
            "x,y,value,k\n0,0,1,a\n1,0,2,a\n0,1,3,a\n",
            ["field.kind=samples", "field.select=['k=b']"],
            "expected at least 3 distinct sample points",
        ),
    ],
)
def test_bad_field_files_get_clear_errors(tmp_path, content, overrides, message):
    path = tmp_path / "g.csv"
    if content is not None:
        path.write_text(content)
    with pytest.raises(FieldDataError) as info:
        field_of(*overrides, f"field.path='{path}'")
    assert message in str(info.value)


def test_bad_npz_keys_and_binary_files(tmp_path):
    np.savez(tmp_path / "g.npz", v=np.ones((3, 3)))
    with pytest.raises(FieldDataError, match="field.npz_key: expected one of v, got 'w'"):
        field_of("field.kind=raster", f"field.path='{tmp_path / 'g.npz'}'", "field.npz_key=w")
    with pytest.raises(FieldDataError, match="field.npz_x_key: expected one of v, got 'x'"):
        field_of("field.kind=raster", f"field.path='{tmp_path / 'g.npz'}'", "field.npz_key=v", "field.npz_x_key=x")
    (tmp_path / "b.csv").write_bytes(b"\xff\xfe\x00binary")
    with pytest.raises(FieldDataError, match="is not UTF-8 text"):
        field_of("field.kind=samples", f"field.path='{tmp_path / 'b.csv'}'")
    (tmp_path / "g.tif").write_bytes(b"II*")
    with pytest.raises(FieldDataError, match="expected a .csv, .npy or .npz grid"):
        field_of("field.kind=raster", f"field.path='{tmp_path / 'g.tif'}'")


def test_the_measured_chamber_light_map_loads_as_raster_and_as_samples(shared_data):
    folder = shared_data / "chamber_par_palmstudio"
    raster = field_of(
        "field.kind=raster",
        f"field.path='{folder / 'par_empty_chamber_grids.npz'}'",
        "field.npz_key=noFelt_z21cm",
        "field.npz_x_key=x_cm",
        "field.npz_y_key=y_cm",
    )
    samples = field_of(
        "field.kind=samples",
        f"field.path='{folder / 'par_empty_chamber_long.csv'}'",
        "field.columns=['x_cm','y_cm','par_umol_m2_s']",
        "field.select=['condition=noFelt','dist_from_lamp_cm=21']",
    )
    xs = np.linspace(0, 1, 41)
    a, b = raster.on_grid(xs, xs), samples.on_grid(xs, xs)
    assert a.min() > 0.05 and a.max() == pytest.approx(1.0, abs=0.05)
    assert np.abs(a - b).max() < 0.15  # bilinear on the grid versus triangulated samples


def test_the_rough_field_is_seeded_and_rough_at_every_scale():
    from world.sim.fields import fractal_surface

    a, b = fractal_surface(128, 0.3, 0), fractal_surface(128, 0.3, 0)
    assert np.array_equal(a, b) and a.min() == 0.0
    assert not np.allclose(a, fractal_surface(128, 0.3, 1))
    # the power spectrum falls as |k|^-(2 H + 2): fit the slope over radial shells
    power = np.abs(np.fft.fft2(a - a.mean())) ** 2
    k = np.hypot(*np.meshgrid(np.fft.fftfreq(128) * 128, np.fft.fftfreq(128) * 128))
    shells = np.arange(2, 50)
    mean = [power[(k >= s - 0.5) & (k < s + 0.5)].mean() for s in shells]
    slope = np.polyfit(np.log(shells), np.log(mean), 1)[0]
    assert slope == pytest.approx(-(2 * 0.3 + 2), abs=0.25)
    phi = field_of("field.kind=rough")
    grid = phi.on_grid(np.linspace(0, 1, 101), np.linspace(0, 1, 101))
    assert grid.min() >= 0.05 - 1e-12 and grid.max() == pytest.approx(1.0, abs=0.02)
    assert not np.allclose(
        grid, field_of("field.kind=rough", "field.rough.seed=1").on_grid(np.linspace(0, 1, 101), np.linspace(0, 1, 101))
    )
    assert field_of("field.kind=rough", "run.seed=7").on_grid(
        np.linspace(0, 1, 101), np.linspace(0, 1, 101)
    ) == pytest.approx(grid)  # the run's seed leaves the field alone


def test_no_affordable_basis_represents_the_rough_field():
    """The LP's worst error at 6 and at 12 centres per side stays a large part of phi's range, while the smooth
    light field is fitted to a few percent."""
    from world.sim.basis_fit import field_range, fit_size

    worst = {}
    for kind in ("rough", "lamps"):
        s = small_scenario(f"field.kind={kind}")
        phi = build_field(s.field, UNIT)
        spread = field_range(phi, UNIT)
        worst[kind] = [fit_size(s, phi, per_side, timed=False).phi_eps_max / spread for per_side in (6, 12)]
    assert min(worst["rough"]) > 0.15 and worst["lamps"][1] < 0.06, worst
    assert worst["rough"][1] > 3 * worst["lamps"][1]
