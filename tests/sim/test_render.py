"""The chunk renderer: bit-identical whatever the chunking (also on a Dask LocalCluster), geometry that
lands where a hand calculation puts it, and counts that calibrate back to the rendered radiance.

The world here is a small analytic one (a ground plane and a box, traced in numpy) so the test is fast
and its geometry is known exactly; shading, sun, atmosphere and band integration are the real ones.
"""

from dataclasses import dataclass, replace
from types import SimpleNamespace

import numpy as np
import pytest

from sim.atmosphere import Atmosphere
from sim.calibrate import calibrate
from sim.materials import MATERIALS as LIBRARY
from sim.materials import material_table
from sim.render import BuiltWorld, RenderContext, counts_lines, render_lines, render_scan, scene_lines
from sim.sensor import SensorEffects
from tests.sim.small_context import small_context
from sim.tracer import cosine_directions

BOX_MIN, BOX_MAX = np.array([8.0, -1.5, 0.0]), np.array([10.0, 1.5, 2.0])
MATERIALS = ("grass_canopy", "dirt", "white_tarp")


class PlaneAndBoxTracer:
    """Ground z = 0 (dirt for x < 5 m, grass beyond; object 0) and a white box (object 1), as sim.tracer.Tracer.

    ``textured``: a texture map on the ground whose z-score is +``z`` north of y = 0 and -``z`` south of it.
    """

    def __init__(self, textured: bool = False, z: float = 2.0):
        self.textured, self.z = textured, z

    def trace(self, origins, directions):
        O, D = np.asarray(origins, float), np.asarray(directions, float)
        n = len(O)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_plane = np.where(D[:, 2] < 0, -O[:, 2] / D[:, 2], np.inf)
            t0, t1 = (BOX_MIN - O) / D, (BOX_MAX - O) / D
        near, far = np.nanmax(np.minimum(t0, t1), 1), np.nanmin(np.maximum(t0, t1), 1)
        t_box = np.where((near <= far) & (near > 0), near, np.inf)
        on_box = t_box < t_plane
        t = np.minimum(t_box, t_plane)
        hit = np.isfinite(t)
        P = O + np.where(hit, t, 0)[:, None] * D
        normal = np.tile([0.0, 0.0, 1.0], (n, 1))
        face = np.argmin(np.abs(np.concatenate([P - BOX_MIN, P - BOX_MAX], 1)), 1)
        box_n = np.zeros((n, 3))
        box_n[np.arange(n), face % 3] = np.where(face < 3, -1.0, 1.0)
        normal[on_box] = box_n[on_box]
        material = np.where(on_box, 2, np.where(P[:, 0] < 5.0, 1, 0))
        return SimpleNamespace(hit=hit, t=np.where(hit, t, np.inf), point=P, normal=normal.astype(np.float32),
                               shading_normal=normal.astype(np.float32),
                               material=np.where(hit, material, -1).astype(np.int32),
                               object=np.where(hit, on_box.astype(int), -1).astype(np.int32),
                               texture_z=np.where(hit & ~on_box & self.textured, np.where(P[:, 1] > 0, self.z, -self.z),
                                                  np.nan)[:, None].astype(np.float32))

    def _from(self, points, normals):
        return np.asarray(points, float) + 1e-6 * np.asarray(normals, float)

    def sun_visibility(self, points, normals, sun_dir):
        s = np.asarray(sun_dir, float)
        facing = np.asarray(normals, float) @ s > 0
        blocked = self.trace(self._from(points, normals), np.broadcast_to(s, (len(points), 3))).hit
        return (facing & ~blocked).astype(float)

    def background(self, points, normals, n_rays, rng):
        D = cosine_directions(np.asarray(normals, float), n_rays, rng)
        O = np.repeat(self._from(points, normals), n_rays, axis=0)
        return D, self.trace(O, D.reshape(-1, 3))

    def background_materials(self, points, normals, n_rays, rng):
        D, h = self.background(points, normals, n_rays, rng)
        return D, np.where(h.hit, h.material, -1).reshape(len(points), n_rays)


@dataclass(frozen=True)
class PlaneAndBox:
    textured: bool = False
    texture_z: float = 2.0

    def build(self) -> BuiltWorld:
        library = tuple(LIBRARY[m] for m in MATERIALS) if self.textured else None
        return BuiltWorld(PlaneAndBoxTracer(self.textured, self.texture_z), material_table(MATERIALS), library)


LINES, DARK = 16, 2


@pytest.fixture(scope="module")
def context() -> RenderContext:
    return small_context(PlaneAndBox(), lines=LINES, dark=DARK, sky_rays=8)


@pytest.fixture(scope="module")
def whole(context):
    return render_lines(context, range(LINES))


def _same(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        assert a[k].tobytes() == b[k].tobytes(), f"{k} differs"


def test_render_lines_is_bit_identical_whatever_the_chunking(context, whole):
    parts = [render_lines(context, c) for c in ([9, 10, 11, 12, 13, 14, 15], [0, 1, 2], [3], [4, 5, 6, 7, 8])]
    order = np.argsort(np.concatenate([[9, 10, 11, 12, 13, 14, 15], [0, 1, 2], [3], [4, 5, 6, 7, 8]]))
    _same(whole, {k: np.concatenate([p[k] for p in parts])[order] for k in whole})


def test_counts_are_bit_identical_whatever_the_blocks(context, whole):
    radiance = whole["radiance"]
    full = counts_lines(context, radiance, 0, LINES)
    for cuts in ([0, 3, 11, 16], [0, 1, 2, 5, 6, 16], [0, 8, 16]):
        blocks = [counts_lines(context, radiance, a, b) for a, b in zip(cuts[:-1], cuts[1:])]
        assert np.array_equal(np.concatenate([b[0] for b in blocks]), full[0])
        assert np.array_equal(np.concatenate([b[1] for b in blocks]), full[1])
    assert np.array_equal(render_scan(context, chunk_lines=5)["counts"], full[0])


@pytest.mark.timeout(180)
def test_a_dask_local_cluster_render_equals_the_local_one(context, whole):
    import distributed

    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  host="127.0.0.1", timeout=60) as cluster, distributed.Client(cluster) as client:
        chunks = [range(0, 5), range(5, 11), range(11, LINES)]
        futures = client.map(render_lines, [context] * len(chunks), chunks, pure=False)
        distributed.wait(futures, timeout=120)
        parts = client.gather(futures)
    _same(whole, {k: np.concatenate([p[k] for p in parts]) for k in whole})


def test_dark_lines_see_no_scene_and_their_counts_are_bias_and_noise(context, whole):
    far = ~scene_lines(context)                           # dark and beyond the PSF's reach of the open lines
    assert np.all(whole["radiance"][far] == 0)
    assert np.all(whole["material"][:DARK] == -1) and np.all(whole["material"][-DARK:] == -1)
    counts, saturated = counts_lines(context, whole["radiance"], 0, LINES)
    assert counts.shape == (LINES, 24, context.instrument.bands) and counts.dtype == np.uint16
    dark = counts[context.shutter_closed].astype(float)
    np.testing.assert_allclose(dark.mean(axis=(0, 1)), context.instrument.bias_counts, atol=1.5)
    assert dark.std(axis=(0, 1)).min() > 1.0            # the noise is there
    assert not saturated.any()


def test_the_first_open_lines_blur_the_scene_beyond_the_shutter_edge_not_a_mirror(context, whole):
    # The optics blur the scene the table passes, not the exposure: the dark lines next to the open ones are
    # rendered (the PSF's reach), so the first open line's counts are the all-open scene's, blurred, there.
    halo = context.effects.psf_size // 2
    lit = scene_lines(context)
    assert lit[DARK - min(DARK, halo):DARK].all() and whole["radiance"][DARK - 1].any()
    quiet = replace(context, effects=replace(context.effects, noise=False))
    got, _ = counts_lines(quiet, whole["radiance"], DARK, DARK + 1)
    all_open = replace(quiet, shutter_closed=np.zeros(LINES, bool))
    ref, _ = counts_lines(all_open, render_lines(all_open, range(LINES))["radiance"], DARK, DARK + 1)
    np.testing.assert_allclose(got.astype(float), ref.astype(float), atol=1.0)   # rounding to counts


def test_the_box_falls_in_the_lines_and_samples_a_hand_calculation_predicts(context, whole):
    inst = context.instrument
    ifov = inst.ifov_deg
    x, y, z = context.mount.position_m
    # The middle of the box's front face (x = 8 m): its scene azimuth and elevation from the aperture.
    dx, dy, dz = BOX_MIN[0] - x, 0.0 - y, 1.0 - z
    az = np.degrees(np.arctan2(dx, dy))
    el = np.degrees(np.arctan2(dz, np.hypot(dx, dy)))
    line = DARK + int(np.floor((az - context.mount.turntable_zero_azimuth_deg) / ifov + 0.5))
    sample = int(np.floor((inst.scan_angle_start_deg - el) / ifov))
    assert whole["object"][line, sample] == 1
    assert whole["material"][line, sample] == MATERIALS.index("white_tarp")
    assert whole["material_fraction"][line, sample] == 1.0 and whole["material2"][line, sample] == -1
    # Mixed pixels: the two shares are parts of the sub-samples, the second never the first's material.
    f1, f2 = whole["material_fraction"], whole["material2_fraction"]
    assert np.all((f1 >= 0) & (f2 >= 0) & (f1 + f2 <= 1.0 + 1e-6))
    assert np.all((whole["material2"] != whole["material"]) | (whole["material2"] < 0))
    edge = (whole["object"] == 1) & (f1 < 1)
    assert edge.any() and np.all(whole["material2"][edge & (f2 > 0)] >= 0)
    np.testing.assert_allclose(whole["range_m"][line, sample], np.hypot(np.hypot(dx, dy), dz), rtol=0.02)
    # Only pixels whose IFOV overlaps the box's angular extent may show it.
    lines, samples = np.nonzero(whole["object"] == 1)
    corners = np.array([[cx, cy, cz] for cx in (8.0, 10.0) for cy in (-1.5, 1.5) for cz in (0.0, 2.0)]) - [x, y, z]
    caz = np.degrees(np.arctan2(corners[:, 0], corners[:, 1]))
    cel = np.degrees(np.arctan2(corners[:, 2], np.hypot(corners[:, 0], corners[:, 1])))
    line_az = context.mount.turntable_zero_azimuth_deg + (lines - DARK) * ifov
    assert np.all(line_az + ifov / 2 >= caz.min()) and np.all(line_az - ifov / 2 <= caz.max())
    sample_el = inst.scan_angle_start_deg - samples * ifov
    assert np.all(sample_el >= cel.min()) and np.all(sample_el - ifov <= cel.max())


def test_truth_images_and_radiance_are_physical(context, whole):
    scene = ~context.shutter_closed
    L = whole["radiance"][scene]
    assert np.isfinite(L).all() and (L > 0).all()
    # Sunlit, the white tarp is brighter than grass and dirt in the visible (550 nm band); the box's face
    # toward the sensor is turned from the sun (scene azimuth ~68 deg, beyond the box) and much darker.
    b = context.instrument.band_index([550.0])[0]
    mat, lit = whole["material"][scene], whole["shadow"][scene] == 0
    white = L[(mat == 2) & lit, b].mean()
    assert white > max(L[(mat == 0) & lit, b].mean(), L[(mat == 1) & lit, b].mean())
    assert L[(mat == 2) & (whole["shadow"][scene] == 1), b].mean() < white / 3
    assert np.all((whole["shadow"][scene] >= 0) & (whole["shadow"][scene] <= 1))
    F = whole["sky_view"][scene]
    assert np.all((F >= 0) & (F <= 1))
    assert np.all(np.isfinite(whole["range_m"][scene]))           # every pixel looks down at the ground


def test_calibrating_the_synthetic_counts_recovers_the_rendered_radiance(context, whole):
    quiet = replace(context, effects=SensorEffects(psf=False, noise=False))
    counts, saturated = counts_lines(quiet, whole["radiance"], 0, LINES)
    inst = quiet.instrument
    cal, flags = calibrate(counts, quiet.shutter_closed, inst.gain, inst.good_bands().astype(int), method="both",
                           bit_depth=inst.bit_depth)
    scene = ~quiet.shutter_closed
    err = np.abs(cal - whole["radiance"])[scene]
    assert np.all(err <= np.asarray(inst.gain) * (1 + 1e-5))     # within one quantisation step
    assert not flags.saturated.any()


def test_context_rejects_inconsistent_records(context):
    with pytest.raises(ValueError, match="times_utc/shutter_closed"):
        replace(context, shutter_closed=context.shutter_closed[:-1])
    with pytest.raises(ValueError, match="line 16 outside"):
        render_lines(context, [16])


def test_tabulated_band_responses_replace_the_gaussians(context, whole):
    inst = context.instrument
    nm = np.arange(300.0, 1200.0, 0.5)
    sigma = np.asarray(inst.band_fwhm_nm)[:, None] / (2 * np.sqrt(2 * np.log(2)))
    gauss = np.exp(-0.5 * ((nm[None, :] - np.asarray(inst.band_center_nm)[:, None]) / sigma) ** 2)
    same = render_lines(replace(context, spectral_response=(nm, gauss)), [6, 7])["radiance"]
    np.testing.assert_allclose(same, whole["radiance"][6:8], rtol=2e-3)
    # A response moved 10 nm to the red sees a different spectrum.
    moved = render_lines(replace(context, spectral_response=(nm + 10.0, gauss)), [6, 7])["radiance"]
    assert np.abs(moved / whole["radiance"][6:8] - 1).max() > 0.01


def test_texture_maps_pick_from_the_material_family(context, whole):
    # Lines 5-6 look north of the box's axis (azimuth < 90 deg: texels z = +2), lines 11-12 south (z = -2).
    lines = [5, 6, 11, 12]
    textured = render_lines(replace(context, world=PlaneAndBox(textured=True)), lines)["radiance"]
    b = context.instrument.band_index([850.0])[0]
    ratio = textured[..., b] / whole["radiance"][lines][..., b]
    ground = (whole["material"][lines] >= 0) & (whole["object"][lines] == 0) & (whole["shadow"][lines] == 0)
    assert ground[:2].sum() > 10 and ground[2:].sum() > 10
    assert np.all(ratio[:2][ground[:2]] > 1.01) and np.all(ratio[2:][ground[2:]] < 0.99)


def _spectral_line(scan, ctx, line, rays):
    """The reference: Schott's big equation per ray and wavelength (``sim.radiometry.radiance``) with the path's
    own spectral transmission and radiance, the sub-samples' spectra averaged, then band-integrated."""
    from sim import atmosphere as atmos
    from sim.materials import family_curve
    from sim.radiometry import mirror_direction, radiance

    table, atm, irr, hits, h = scan.world.materials, ctx.atmosphere, rays.light[0], rays.hits, rays.h
    to_sun = scan.to_sun[line]
    n = len(rays.dirs)
    L = np.zeros((n, table.wavelength_nm.size))
    miss = ~hits.hit
    L[miss] = atmos.sky_radiance(rays.dirs[miss], to_sun, irr.E_diffuse, atm.sky_type)
    mat, Ns, to_viewer = hits.material[h], hits.shading_normal[h].astype(float), -rays.dirs[h]
    refl = table.reflectance[mat]
    z = hits.texture_z[h, 0] if scan.world.library else np.full(len(h), np.nan)
    for m in np.unique(mat[np.isfinite(z)]):
        sel = (mat == m) & np.isfinite(z)
        refl[sel] = family_curve(scan.world.library[m], z[sel], table.wavelength_nm)
    counts = np.stack([(rays.background == j).sum(1) for j in range(len(table.names))], 1).astype(float)
    L_b = counts / np.maximum(counts.sum(1, keepdims=True), 1) @ table.reflectance * (irr.E_global_horizontal / np.pi)
    L[h] = radiance(refl, Ns @ to_sun, rays.visibility, rays.sky_view, irr.E_dir_normal, irr.E_diffuse,
                    sky_weight=rays.sky_weight, background=L_b, path_transmission=scan.path.transmission(hits.t[h]),
                    path_radiance=scan.path.radiance(hits.t[h], rays.dirs[h]), specular_rho=table.specular_rho[mat],
                    specular_alpha=table.specular_alpha[mat], normal=Ns, to_viewer=to_viewer, to_sun=to_sun,
                    sky_mirror_radiance=atmos.sky_radiance(mirror_direction(Ns, to_viewer), to_sun, irr.E_diffuse,
                                                           atm.sky_type))
    k = ctx.oversampling ** 2
    return L.reshape(-1, k, L.shape[1]).mean(axis=1) @ scan.bands.T


@pytest.mark.parametrize("texture_z", [2.0, 6.0])  # 6: the grass family curve clips at [0, 1] (spectral rows)
def test_band_space_shading_equals_the_spectral_big_equation(context, texture_z):
    from sim.render import _scan, _shade, _trace_line

    ctx = replace(context, world=PlaneAndBox(textured=True, texture_z=texture_z))
    scan = _scan(ctx)
    worst = 0.0
    for line in (3, 7, 12):   # the box's shaded face (lit by the grass around it) is in line 7
        rays = _trace_line(scan, ctx, line)
        fast, exact = _shade(scan, ctx, line, rays), _spectral_line(scan, ctx, line, rays)
        worst = max(worst, np.abs(fast / exact - 1.0).max())
    assert worst < 5e-5, f"band-space shading differs from the spectral big equation by {worst:.2e}"


def test_path_radiance_components_recombine_to_the_path_radiance():
    from sim.atmosphere import AtmosphericPath, solar_irradiance
    from sim.pose import look_direction

    atm = Atmosphere(990.0, 22.0, 60.0)
    path = AtmosphericPath.build(atm, solar_irradiance(atm, 53.3, 240), look_direction(68.07, 36.7))
    r = np.array([0.0, 1.0, 30.0, 500.0, 1400.0, 6.0e4])
    v = look_direction(np.array([10.0, 90.0, 200.0, 68.0, 250.0, 0.0]),
                       np.array([-10.0, -20.0, -30.0, -5.0, -1.0, 0.0]))
    parts = np.einsum("nj,njw->nw", path.phase_weights(v), path.radiance_components(r))
    np.testing.assert_allclose(parts, path.radiance(r, v), rtol=1e-12, atol=1e-12)
