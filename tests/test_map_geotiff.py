"""A GeoTIFF's own georeference (issue 14): the UTM formula, reading the GeoTIFF tags (written here
with Pillow around the NAIP images of ../shared/aerial), the round trip against the world-YAML
path, the reprojection of latitude/longitude grids, and the errors for what is not supported."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from companion.core.map.crs import Crs, CrsError, UTM_K0, latlon_to_utm, utm_to_latlon
from companion.core.map.georef import WGS84_A, WGS84_F, MapGeoref, latlon_to_ne

AERIAL = Path(__file__).parents[1].parent / "shared" / "aerial"
N20 = AERIAL / "naip_m_4709963_se_20200831_rgb.png"
needs_naip = pytest.mark.skipif(not N20.is_file(), reason="../shared/aerial absent")

# ------------------------------------------------------------------------------------- UTM
KNOWN = [  # (lat, lon) -> (easting, northing, zone, south), published to the metre
    ((50.77535, 6.08389), (294409, 5628898, 32, False)),      # Aachen
    ((40.71435, -74.00597), (583960, 4507523, 18, False)),    # New York
    ((-41.28646, 174.77624), (313784, 5427057, 60, True)),    # Wellington
    ((-33.92487, 18.42406), (261878, 6243186, 34, True)),     # Cape Town
    ((64.83778, -147.71639), (466013, 7190568, 6, False)),    # Fairbanks
    ((56.79680, -5.00601), (377486, 6296562, 30, False)),     # Ben Nevis
]


def _meridian_arc(lat_deg: float) -> float:
    """Length of the WGS84 meridian from the equator to lat, m (Gauss-Legendre quadrature)."""
    e2 = WGS84_F * (2 - WGS84_F)
    x, w = np.polynomial.legendre.leggauss(64)
    phi = math.radians(lat_deg)
    t = 0.5 * phi * (x + 1)
    return 0.5 * phi * float(np.sum(w * WGS84_A * (1 - e2) / (1 - e2 * np.sin(t) ** 2) ** 1.5))


def test_utm_on_the_central_meridian_is_the_scaled_meridian_arc():
    # the defining property of the transverse Mercator: the central meridian is true to scale k0
    for lat in (0.5, 10.0, 30.0, 47.0, 60.0, 75.0, 84.0):
        e, n = latlon_to_utm(lat, 9.0, 32)
        assert e == pytest.approx(500000.0, abs=1e-6)
        assert n == pytest.approx(UTM_K0 * _meridian_arc(lat), abs=1e-3)
        e, n = latlon_to_utm(-lat, 9.0, 32, south=True)
        assert n == pytest.approx(10_000_000.0 - UTM_K0 * _meridian_arc(lat), abs=1e-3)


def test_utm_known_points_and_inverse():
    for (lat, lon), (e0, n0, zone, south) in KNOWN:
        e, n = latlon_to_utm(lat, lon, zone, south)
        assert abs(e - e0) <= 0.5 and abs(n - n0) <= 0.5, (lat, lon, e - e0, n - n0)
    rng = np.random.default_rng(3)
    for z, south in ((1, False), (14, False), (32, True), (60, True)):
        lat = rng.uniform(-80, 0, 2000) if south else rng.uniform(0, 84, 2000)
        lon = 6.0 * z - 183.0 + rng.uniform(-4.0, 4.0, 2000)     # 1 deg beyond the zone's edge
        e, n = latlon_to_utm(lat, lon, z, south)
        la, lo = utm_to_latlon(e, n, z, south)
        # 1e-9 deg = 0.1 mm
        assert np.abs(la - lat).max() < 1e-9 and np.abs((lo - lon + 180) % 360 - 180).max() < 1e-9
    with pytest.raises(CrsError, match="central meridian"):
        latlon_to_utm(47.0, 20.0, 14)
    with pytest.raises(CrsError, match="outside zone"):
        utm_to_latlon(5_000_000.0, 5_000_000.0, 14)


def test_utm_scale_and_convergence_off_the_central_meridian():
    """Grid distance / ground distance (exact, ECEF) and the grid bearing of a parallel match the
    transverse Mercator's scale k0 / sqrt(1 - B^2) and convergence atan(tan dl sin lat)
    (spherical forms: good to 1e-5 and 1e-4 deg on the ellipsoid, which is what is checked)."""
    for dl in (0.0, 1.0, 3.0, 4.0):
        lat, lon = 47.0, 9.0 + dl
        d = 1e-4
        e1, n1 = latlon_to_utm(lat, lon - d, 32)
        e2, n2 = latlon_to_utm(lat, lon + d, 32)
        ne = latlon_to_ne([lat, lat], [lon - d, lon + d], lat, lon)
        k = math.hypot(e2 - e1, n2 - n1) / float(np.linalg.norm(ne[1] - ne[0]))
        b = math.cos(math.radians(lat)) * math.sin(math.radians(dl))
        assert k == pytest.approx(UTM_K0 / math.sqrt(1 - b * b), abs=1e-5)
        gamma = math.degrees(math.atan2(n2 - n1, e2 - e1))
        assert gamma == pytest.approx(math.degrees(math.atan(math.tan(math.radians(dl))
                                                             * math.sin(math.radians(lat)))), abs=1e-4)


def test_crs_codes():
    assert Crs.from_epsg(32614).zone == 14 and not Crs.from_epsg(32614).south
    assert Crs.from_epsg(32733).south and Crs.from_epsg(32733).zone == 33
    assert Crs.from_epsg(26914).zone == 14 and "NAD83" in Crs.from_epsg(26914).note
    assert Crs.from_epsg(25832).zone == 32 and "ETRS89" in Crs.from_epsg(25832).note
    assert Crs.from_epsg(4326).kind == "geographic" and Crs.from_epsg(4326).note == ""
    for bad in (3857, 2056, 27700, 32661):
        with pytest.raises(CrsError, match="not supported"):
            Crs.from_epsg(bad)


# ------------------------------------------------------------------------------------- GeoTIFF
def _tags(**kw) -> "object":
    """A Pillow tag directory: scale=(sx, sy), tie=(I, J, X, Y), transform=16 values, keys={id:
    value}, nodata=str, extra=(...)."""
    from PIL import TiffImagePlugin
    ifd = TiffImagePlugin.ImageFileDirectory_v2()
    if "scale" in kw:
        ifd[33550] = (float(kw["scale"][0]), float(kw["scale"][1]), 0.0)
        ifd.tagtype[33550] = 12
    if "tie" in kw:
        i, j, x, y = kw["tie"]
        ifd[33922] = (float(i), float(j), 0.0, float(x), float(y), 0.0)
        ifd.tagtype[33922] = 12
    if "transform" in kw:
        ifd[34264] = tuple(float(v) for v in kw["transform"])
        ifd.tagtype[34264] = 12
    if "keys" in kw:
        keys = kw["keys"]
        d = [1, 1, 0, len(keys)]
        for k in sorted(keys):
            d += [k, 0, 1, int(keys[k])]
        ifd[34735] = tuple(d)
        ifd.tagtype[34735] = 3
    if "nodata" in kw:
        ifd[42113] = kw["nodata"]
        ifd.tagtype[42113] = 2
    return ifd


def _utm_keys(epsg=32614, raster_type=1):
    return {1024: 1, 1025: raster_type, 3072: epsg}


def _write_tiff(path, img_bgr, ifd, alpha=True):
    """img_bgr (H, W, 3 or 4) as a TIFF with the tags of ifd. A 4-band image is written as RGBA
    (Pillow marks band 4 ExtraSamples = 2, unassociated alpha); alpha=False patches that to 0
    (unspecified: a 4th band that is not alpha, like NAIP's near-infrared)."""
    from PIL import Image
    a = np.ascontiguousarray(img_bgr[..., [2, 1, 0, 3][:img_bgr.shape[2]]])
    Image.fromarray(a, mode="RGBA" if a.shape[2] == 4 else "RGB").save(path, tiffinfo=ifd)
    if not alpha:
        entry = bytes.fromhex("520103000100000002000000")       # tag 338, SHORT, 1, value 2
        b = Path(path).read_bytes()
        assert b.count(entry) == 1
        Path(path).write_bytes(b.replace(entry, entry[:8] + bytes(4)))
    return Path(path)


@pytest.fixture(scope="module")
def naip_bgr():
    import cv2
    img = cv2.imread(str(N20))
    return np.ascontiguousarray(img[100:420, 200:620])         # 420 x 320 px: quick builds


LAT0, LON0 = 47.03, -98.97          # the NAIP tile's place (zone 14)
MPP = 0.5                           # taken as 0.5 m/px (docs/map.md)


@needs_naip
def test_utm_geotiff_puts_every_pixel_where_its_coordinates_say(tmp_path, naip_bgr):
    from companion.io.mapfile import read_ortho
    e0, n0 = (float(v) for v in latlon_to_utm(LAT0, LON0, 14))
    e0, n0 = round(e0, 1), round(n0, 1)
    p = _write_tiff(tmp_path / "o.tif", naip_bgr, _tags(scale=(MPP, MPP), tie=(0, 0, e0, n0),
                                                        keys=_utm_keys()))
    o = read_ortho(p)
    assert "GeoTIFF tags" in o.how and "UTM zone 14N" in o.how
    assert o.gray.shape == naip_bgr.shape[:2] and o.valid is None
    g = o.georef
    H, W = o.gray.shape
    rng = np.random.default_rng(0)
    rc = np.column_stack([rng.uniform(-0.5, H - 0.5, 200), rng.uniform(-0.5, W - 0.5, 200)])
    rc = np.vstack([rc, [[-0.5, -0.5], [H - 0.5, W - 0.5]]])
    # by hand: PixelIsArea, the tiepoint is the top-left corner of the top-left pixel
    e = e0 + (rc[:, 1] + 0.5) * MPP
    n = n0 - (rc[:, 0] + 0.5) * MPP
    lat, lon = utm_to_latlon(e, n, 14)
    truth = latlon_to_ne(lat, lon, g.ref_lat, g.ref_lon)
    assert np.abs(g.pixel_to_ne(rc) - truth).max() < 0.005
    # UTM's scale and convergence at the place (2 km east of the central meridian)
    assert g.mpp == pytest.approx(MPP / 0.99960, rel=2e-5)
    assert 0.02 < g.rotation_deg < 0.03


@needs_naip
def test_geotiff_and_world_yaml_give_the_same_map(tmp_path, naip_bgr):
    """The round trip: the GeoTIFF's georeference written as a world YAML beside a PNG of the
    same pixels reads back exactly, and both build byte-identical map packages. Tiepoint + scale,
    the equivalent ModelTransformationTag and PixelIsPoint give the same georeference."""
    import cv2
    from companion.io.mapfile import build_map, load_map, read_ortho, read_world, world_yaml
    e0, n0 = 480000.0, 5210000.0
    tif = _write_tiff(tmp_path / "a.tif", naip_bgr, _tags(scale=(MPP, MPP), tie=(0, 0, e0, n0),
                                                          keys=_utm_keys()))
    geo = read_ortho(tif).georef
    mat = [MPP, 0, 0, e0, 0, -MPP, 0, n0, 0, 0, 0, 0, 0, 0, 0, 1]
    t2 = _write_tiff(tmp_path / "b.tif", naip_bgr, _tags(transform=mat, keys=_utm_keys()))
    assert read_ortho(t2).georef == geo
    # PixelIsPoint: the tiepoint names the centre of the top-left pixel
    t3 = _write_tiff(tmp_path / "c.tif", naip_bgr,
                     _tags(scale=(MPP, MPP), tie=(0, 0, e0 + MPP / 2, n0 - MPP / 2),
                           keys=_utm_keys(raster_type=2)))
    g3 = read_ortho(t3).georef
    assert g3.ref_lat == pytest.approx(geo.ref_lat, abs=1e-12)
    assert g3.ref_lon == pytest.approx(geo.ref_lon, abs=1e-12)
    assert g3.mpp == pytest.approx(geo.mpp, rel=1e-12)
    png = tmp_path / "p.png"
    cv2.imwrite(str(png), naip_bgr)
    (tmp_path / "p.yaml").write_text(world_yaml(geo))
    assert read_world(tmp_path / "p.yaml") == geo
    assert read_ortho(png).georef == geo
    build_map(tif, tmp_path / "m_tif", max_levels=2, progress=False)
    build_map(png, tmp_path / "m_png", max_levels=2, progress=False)
    a, b = load_map(tmp_path / "m_tif"), load_map(tmp_path / "m_png")
    assert a.georef == b.georef == geo
    assert "GeoTIFF tags" in a.georef_from and "world file" in b.georef_from
    for la, lb in zip(a.levels, b.levels):
        assert np.array_equal(la.tiles, lb.tiles) and np.array_equal(la.index, lb.index)
    # a world YAML beside the GeoTIFF wins over its tags
    (tmp_path / "a.yaml").write_text("lat: 10.0\nlon: 20.0\nmpp: 2.0\n")
    assert read_ortho(tif).georef.ref_lat == 10.0


@needs_naip
def test_rotated_utm_grid_is_read_as_a_rotated_map(tmp_path, naip_bgr):
    from companion.io.mapfile import read_ortho
    a = math.radians(30.0)            # image up 30 deg clockwise from grid north
    e0, n0 = 480000.0, 5210000.0
    # column -> (cos a, -sin a) * MPP in (E, N); row -> (-sin a, -cos a) * MPP
    mat = [MPP * math.cos(a), -MPP * math.sin(a), 0, e0, -MPP * math.sin(a), -MPP * math.cos(a),
           0, n0, 0, 0, 0, 0, 0, 0, 0, 1]
    o = read_ortho(_write_tiff(tmp_path / "r.tif", naip_bgr, _tags(transform=mat, keys=_utm_keys())))
    # + the grid's own convergence at the image centre (west of the central meridian: < 0)
    H, W = naip_bgr.shape[:2]
    ec = e0 + mat[0] * W / 2 + mat[1] * H / 2
    nc = n0 + mat[4] * W / 2 + mat[5] * H / 2
    lat, lon = utm_to_latlon(ec, nc, 14)
    (e1, e2), (n1, n2) = latlon_to_utm([lat, lat], [lon - 1e-4, lon + 1e-4], 14)
    gamma = math.degrees(math.atan2(n2 - n1, e2 - e1))
    assert -0.25 < gamma < -0.15
    assert o.georef.rotation_deg == pytest.approx(30.0 + gamma, abs=1e-4)
    assert o.gray.shape == naip_bgr.shape[:2]       # a similarity: used as it is


def _check_reprojected(o, src_gray, pixel_to_latlon, tol):
    """Every source pixel's value is found at its own lat/lon in the reprojected map."""
    import cv2
    g = o.georef
    H, W = src_gray.shape
    rng = np.random.default_rng(1)
    rc = np.column_stack([rng.integers(3, H - 3, 400), rng.integers(3, W - 3, 400)]).astype(float)
    lat, lon = pixel_to_latlon(rc)
    out_rc = g.ne_to_pixel(latlon_to_ne(lat, lon, g.ref_lat, g.ref_lon))
    m = cv2.remap(o.gray.astype(np.float32), out_rc[:, 1].astype(np.float32).reshape(1, -1),
                  out_rc[:, 0].astype(np.float32).reshape(1, -1), cv2.INTER_LINEAR)[0]
    v = src_gray[rc[:, 0].astype(int), rc[:, 1].astype(int)].astype(np.float32)
    assert np.abs(m - v).mean() < tol and np.median(np.abs(m - v)) < tol
    assert o.valid is not None and o.valid[np.rint(out_rc[:, 0]).astype(int),
                                           np.rint(out_rc[:, 1]).astype(int)].all()


def _smooth(img_bgr):
    import cv2
    return cv2.GaussianBlur(img_bgr, (0, 0), 2.0)


@needs_naip
def test_latlon_geotiff_is_resampled_onto_a_metric_grid(tmp_path, naip_bgr):
    import cv2
    from companion.io.mapfile import read_ortho
    img = _smooth(naip_bgr)
    d = 1e-5                                              # 1.11 m north-south, 0.76 m east-west
    tags = _tags(scale=(d, d), tie=(0, 0, LON0, LAT0), keys={1024: 2, 1025: 1, 2048: 4326})
    o = read_ortho(_write_tiff(tmp_path / "g.tif", img, tags))
    assert "resampled onto a north-up" in o.how
    assert o.georef.rotation_deg == 0.0
    # the finer axis of a pixel at the centre: east-west
    lat_c, lon_c = LAT0 - 160 * d, LON0 + 210 * d
    ew = latlon_to_ne(lat_c, lon_c + d, lat_c, lon_c)[1]
    assert o.georef.mpp == pytest.approx(ew, rel=1e-3) and 0.75 < ew < 0.77
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)

    def p2ll(rc):
        return LAT0 - (rc[:, 0] + 0.5) * d, LON0 + (rc[:, 1] + 0.5) * d
    _check_reprojected(o, gray, p2ll, tol=1.5)


@needs_naip
def test_a_utm_map_too_big_for_one_similarity_is_resampled(tmp_path, naip_bgr):
    """420 x 320 px at 60 m/px = 25 x 19 km, 300 km from the central meridian: one pixel size
    and rotation are off by ~1 m at the corners, so it is resampled (and then exact)."""
    import cv2
    from companion.core.map.reproject import output_grid, source_lattice
    from companion.io.geotiff import geotiff_from_tags
    from companion.io.mapfile import read_ortho
    img = _smooth(naip_bgr)
    s = 60.0
    tags = _tags(scale=(s, s), tie=(0, 0, 800000.0, 5300000.0), keys=_utm_keys())
    o = read_ortho(_write_tiff(tmp_path / "big.tif", img, tags))
    assert "resampled" in o.how and "off by up to" in o.how
    gt = geotiff_from_tags(dict(tags))
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    _check_reprojected(o, gray, gt.pixel_to_latlon, tol=1.5)
    # the coarse lattice interpolated in between is as good as the exact mapping (< 0.01 px)
    from companion.core.map.reproject import _interp
    geo, shape = output_grid(gray.shape, gt.pixel_to_latlon)
    rs, cs, src = source_lattice(geo, shape, gt.latlon_to_pixel, 16)
    r1, c1, exact = source_lattice(geo, shape, gt.latlon_to_pixel, 1)
    interp = _interp(rs, cs, src, 0, shape[0], 0, shape[1], 16)
    assert np.abs(interp - exact[:shape[0], :shape[1]]).max() < 0.01


@needs_naip
def test_geotiff_bands_nodata_and_16_bit(tmp_path, naip_bgr):
    from companion.io.mapfile import read_ortho
    tags = lambda **k: _tags(scale=(MPP, MPP), tie=(0, 0, 480000.0, 5210000.0), keys=_utm_keys(), **k)
    img = naip_bgr.copy()
    img[:30, :40] = 0
    o = read_ortho(_write_tiff(tmp_path / "nd.tif", img, tags(nodata="0")))
    assert o.valid is not None and not o.valid[:30, :40].any() and o.valid[40:, 50:].all()
    # a 4th band is alpha only when ExtraSamples says so (NAIP's is near-infrared)
    rgbn = np.dstack([naip_bgr, np.zeros(naip_bgr.shape[:2], np.uint8)])
    rgbn[50:, :, 3] = 255
    o = read_ortho(_write_tiff(tmp_path / "n.tif", rgbn, tags(), alpha=False))
    assert o.valid is None
    assert np.abs(o.gray.astype(int) - read_ortho(_write_tiff(tmp_path / "n3.tif", naip_bgr,
                                                               tags())).gray).max() == 0
    o = read_ortho(_write_tiff(tmp_path / "al.tif", rgbn, tags()))
    assert o.valid is not None and not o.valid[:50].any() and o.valid[50:].all()
    # 12-bit data in 16 bits is stretched, not divided down to 16 grey levels
    from PIL import Image
    g12 = (naip_bgr[..., 1].astype(np.uint16) * 16)
    p = tmp_path / "g16.tif"
    Image.fromarray(g12).save(p, tiffinfo=tags())
    o = read_ortho(p)
    assert o.gray.max() - o.gray.min() > 240                 # (/257 would leave 0..15)
    assert len(np.unique(o.gray)) >= 0.8 * len(np.unique(g12))     # (the 0.1 % tails clipped)


def test_unsupported_or_broken_geotiffs_say_what_to_do(tmp_path):
    from companion.io.mapfile import MapFormatError, read_ortho
    img = (np.random.default_rng(0).uniform(0, 255, (80, 90, 3))).astype(np.uint8)
    geo = dict(scale=(1.0, 1.0), tie=(0, 0, 480000.0, 5210000.0))
    cases = [
        (dict(geo, keys={1024: 1, 3072: 3857}), "EPSG:3857 is not supported"),
        (dict(geo, keys={1024: 1, 3072: 32767}), "user-defined"),
        (dict(geo, keys={1024: 1, 3072: 32614, 3076: 9003}), "not metres"),
        (dict(geo, keys={1024: 2, 2048: 4326, 2054: 9101}), "not degrees"),
        (dict(geo, keys={1024: 1, 3072: 4326}), "does not match"),
        (dict(geo, keys={1024: 3}), "geocentric"),
        (dict(tie=(0, 0, 480000.0, 5210000.0), keys={1024: 1, 3072: 32614}), "no ModelPixelScaleTag"),
        (dict(geo, keys={}), "name no coordinate system"),
        (dict(scale=(1.0, 1.0), tie=(0, 0, 3e6, 5e6), keys={1024: 1, 3072: 32614}), "far outside zone"),
        (dict(scale=(1.0, 1.0), tie=(0, 0, 10.0, 100.0), keys={1024: 2, 2048: 4326}), "latitude"),
    ]
    for k, (kw, msg) in enumerate(cases):
        p = _write_tiff(tmp_path / f"bad{k}.tif", img, _tags(**kw))
        with pytest.raises(MapFormatError, match=msg) as e:
            read_ortho(p)
        assert "world YAML" in str(e.value) and str(p) in str(e.value), (msg, str(e.value))
    # a plain TIFF without tags and no world file
    p = _write_tiff(tmp_path / "plain.tif", img, _tags())
    with pytest.raises(MapFormatError, match="without GeoTIFF georeference tags"):
        read_ortho(p)
    # a truncated TIFF: its header cannot be read
    good = _write_tiff(tmp_path / "t.tif", img, _tags(scale=(1.0, 1.0), tie=(0, 0, 480000.0, 5210000.0),
                                                      keys=_utm_keys()))
    cut = tmp_path / "cut.tif"
    cut.write_bytes(good.read_bytes()[:12])
    with pytest.raises(MapFormatError, match="cut.tif"):
        read_ortho(cut)
    # NAD83 UTM (how NAIP is distributed) is read, and the datum is said
    p = _write_tiff(tmp_path / "nad.tif", img, _tags(**geo, keys={1024: 1, 3072: 26914}))
    assert "NAD83 taken as WGS84" in read_ortho(p).how


@needs_naip
def test_map_build_command_reads_a_geotiff(tmp_path, naip_bgr, capsys):
    import argparse
    from companion.commands import map as cmd
    p = _write_tiff(tmp_path / "o.tif", naip_bgr,
                    _tags(scale=(MPP, MPP), tie=(0, 0, 480000.0, 5210000.0), keys=_utm_keys()))
    ap = argparse.ArgumentParser()
    cmd.add_arguments(ap)
    assert cmd.run(ap.parse_args(["build", str(p), "--out", str(tmp_path / "m"), "--levels", "2",
                                  "--no-progress"])) == 0
    out = capsys.readouterr().out
    assert "georeference from GeoTIFF tags: EPSG:32614 (WGS84 UTM zone 14N)" in out
    assert cmd.run(ap.parse_args(["build", str(tmp_path / "none.tif"), "--out", str(tmp_path / "x")])) == 2
    assert "no such orthophoto" in capsys.readouterr().err


def test_build_resampled_to_mpp_keeps_the_georeference(tmp_path):
    """--mpp resamples by exactly the asked factor: a blob stays at its lat/lon."""
    import cv2
    from companion.io.mapfile import build_map, read_ortho
    H, W = 240, 301
    yy, xx = np.mgrid[0:H, 0:W]
    blob = (200 * np.exp(-0.5 * (((yy - 171.3) / 5.0) ** 2 + ((xx - 57.8) / 5.0) ** 2))).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "b.png"), blob)
    (tmp_path / "b.yaml").write_text("lat: 47.0\nlon: -99.0\nmpp: 0.4\npixel: [10.0, 20.0]\n")
    g0 = read_ortho(tmp_path / "b.png").georef
    r = build_map(tmp_path / "b.png", tmp_path / "m", mpp=1.1, max_levels=1, progress=False)
    g = cv2.imread(str(tmp_path / "m" / "level0_gray.png"), cv2.IMREAD_GRAYSCALE).astype(float)
    cen = np.array([(g * yy[:g.shape[0], :g.shape[1]]).sum(), (g * xx[:g.shape[0], :g.shape[1]]).sum()]) / g.sum()
    want = r.georef.ne_to_pixel(g0.pixel_to_ne([171.3, 57.8]))
    assert r.georef.mpp == 1.1 and np.abs(cen - want).max() < 0.05, (cen, want)
