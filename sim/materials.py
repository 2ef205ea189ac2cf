"""The spectral library: reflectance (and transmittance) of the scene's materials.

Every curve is held on ``NATIVE_WAVELENGTH_NM`` (350-1100 nm, 1 nm) and
resampled to a model grid by bin averaging (``resample``). Sources:

* Leaves, needles and grass blades: PROSPECT-D (Feret et al. 2017, Remote
  Sens. Environ. 193, 204-215) through PyPI ``prosail``
  (``prosail.run_prospect``), with the parameters stated per material.
  PROSPECT-D's absorption tables start at 400 nm; below it the 400 nm value
  is held (leaf reflectance is flat and low there).
* Grass canopy: 4SAIL (Verhoef et al. 2007) through ``prosail.run_sail``, the
  bi-hemispherical reflectance of a PROSPECT-D grass sward over the dirt.
* Dirt and soil: ``prosail``'s two soil spectra (dry and wet, from the
  PROSAIL distribution, Jacquemoud et al. 2009), mixed by ``psoil`` and scaled
  by brightness ``rsoil`` as 4SAIL does; held below 400 nm.
* Man-made surfaces, bark, rock and flags: parametric curves, a monotone
  (PCHIP) interpolation through anchor reflectances that are this project's
  estimates of the class (pigment edges where the pigment puts them: TiO2
  whites fall below ~410 nm, red dyes rise at ~600 nm, IR-reflective
  camouflage paints rise at the red edge). They are not measurements; each
  ``source`` says so, and a measured curve replaces one by name.
* Ward specular lobes (``specular_rho``, ``specular_alpha``) for the glossy
  ceramic panels, tarps, paints and metal: of the order of Ward's (1992)
  measured glossy surfaces, and, as in the thesis (sec. 4.1), what lets the
  panels and the black tarp reach their measured radiance.

Families: a material may carry ``family`` member curves (natural variation
of its parameters: chlorophyll for leaves, LAI for grass, moisture and
brightness for soil, a +-8 % brightness spread for man-made surfaces) from
which texture maps pick, by z-score, either the synthetic curve
mean + z std (``family_curve``) or the member whose band z-scores lie nearest
(``pick_family_member``, single- or multi-band, DIRSIG's way).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import prosail
from scipy.interpolate import PchipInterpolator

from sim.radiometry import MODEL_WAVELENGTH_NM

NATIVE_WAVELENGTH_NM = np.arange(350.0, 1101.0, 1.0)


@dataclass(frozen=True, eq=False)
class Material:
    """One material on ``NATIVE_WAVELENGTH_NM``. ``back`` names the material of the back face of a
    double-sided facet."""

    name: str
    reflectance: np.ndarray
    source: str
    transmittance: np.ndarray | None = None
    specular_rho: float = 0.0
    specular_alpha: float = 0.0
    family: np.ndarray | None = field(default=None, repr=False)
    back: str | None = None

    def reflectance_at(self, wavelength_nm=MODEL_WAVELENGTH_NM) -> np.ndarray:
        return resample(self.reflectance, wavelength_nm)

    def transmittance_at(self, wavelength_nm=MODEL_WAVELENGTH_NM) -> np.ndarray:
        if self.transmittance is None:
            return np.zeros(np.size(wavelength_nm))
        return resample(self.transmittance, wavelength_nm)

    def family_at(self, wavelength_nm=MODEL_WAVELENGTH_NM) -> np.ndarray:
        """Family members ``(k, W)`` (the material's own curve alone when it has no family)."""
        fam = self.reflectance[None, :] if self.family is None else self.family
        return resample(fam, wavelength_nm)


def resample(curve, wavelength_nm) -> np.ndarray:
    """Native-grid curve(s) ``(..., N)`` averaged over the bins of ``wavelength_nm`` ``(W,)``.

    A bin runs between the midpoints to the neighbouring grid values (the end
    bins are symmetric); the average is exact for the piecewise-linear curve.
    The native grid itself returns the curve unchanged.
    """
    c = np.asarray(curve, float)
    x = NATIVE_WAVELENGTH_NM
    wl = np.atleast_1d(np.asarray(wavelength_nm, float))
    if wl.shape == x.shape and np.allclose(wl, x):
        return c.copy()
    if wl.size == 1:
        return np.stack([np.interp(wl, x, row) for row in c.reshape(-1, x.size)]).reshape(*c.shape[:-1], 1)
    mid = 0.5 * (wl[1:] + wl[:-1])
    edges = np.concatenate([[wl[0] - (mid[0] - wl[0])], mid, [wl[-1] + (wl[-1] - mid[-1])]])
    if edges[0] < x[0] - 1e-9 or edges[-1] > x[-1] + 1e-9:
        raise ValueError(f"wavelength_nm: bins {edges[0]:.1f}-{edges[-1]:.1f} nm reach outside the library's "
                         f"{x[0]:.0f}-{x[-1]:.0f} nm")
    flat = c.reshape(-1, x.size)
    cum = np.concatenate([np.zeros((flat.shape[0], 1)),
                          np.cumsum(0.5 * (flat[:, 1:] + flat[:, :-1]) * np.diff(x), axis=1)], axis=1)
    # integral of the linear interpolant from x[0] to each bin edge
    i = np.clip(np.searchsorted(x, edges, side="right") - 1, 0, x.size - 2)
    y_e = np.stack([np.interp(edges, x, row) for row in flat])
    dx = edges - x[i]
    integral = cum[:, i] + 0.5 * (flat[:, i] + y_e) * dx
    return (np.diff(integral, axis=1) / np.diff(edges)).reshape(*c.shape[:-1], wl.size)


# --- sources -------------------------------------------------------------------------------

def _hold_below_400(y400_2500: np.ndarray) -> np.ndarray:
    """A prosail curve (400-2500 nm, 1 nm) on the native grid, its 400 nm value held below 400 nm."""
    return np.interp(NATIVE_WAVELENGTH_NM, np.arange(400.0, 2501.0), y400_2500)


def prospect_d(n: float, cab: float, car: float, ant: float, cbrown: float, cw: float, cm: float):
    """Leaf reflectance and transmittance by PROSPECT-D (``prosail.run_prospect``).

    n: structure parameter; cab, car, ant: chlorophyll, carotenoid, anthocyanin
    [ug cm-2]; cbrown: brown pigment [-]; cw: equivalent water thickness [cm];
    cm: dry matter [g cm-2].
    """
    _, r, t = prosail.run_prospect(n, cab, car, cbrown, cw, cm, ant=ant, prospect_version="D")
    return _hold_below_400(r), _hold_below_400(t)


@lru_cache(maxsize=1)
def _soil_pair():
    s = prosail.spectral_library.get_spectra().soil
    return _hold_below_400(s.rsoil1), _hold_below_400(s.rsoil2)


def soil(rsoil: float, psoil: float) -> np.ndarray:
    """Soil reflectance rsoil (psoil r_dry + (1 - psoil) r_wet), prosail's spectra (4SAIL's soil model)."""
    dry, wet = _soil_pair()
    return rsoil * (psoil * dry + (1.0 - psoil) * wet)


def sail_canopy_bhr(leaf_r, leaf_t, soil_r, lai: float, mean_leaf_angle_deg: float, hotspot: float = 0.05,
                    sun_zenith_deg: float = 45.0) -> np.ndarray:
    """Canopy bi-hemispherical reflectance by 4SAIL (``prosail.run_sail``, ellipsoidal leaf angles)."""
    def full(y):  # 4SAIL wants 400-2500 nm; beyond 1100 nm hold the last value (it is not used)
        return np.interp(np.arange(400.0, 2501.0), NATIVE_WAVELENGTH_NM, y)

    bhr = prosail.run_sail(full(leaf_r), full(leaf_t), lai, mean_leaf_angle_deg, hotspot, sun_zenith_deg, 0.0, 0.0,
                           typelidf=2, rsoil0=full(soil_r), factor="BHR")
    return _hold_below_400(np.asarray(bhr, float))


def parametric(anchors: dict[float, float]) -> np.ndarray:
    """Monotone cubic (PCHIP) curve through anchor reflectances {nm: r}, on the native grid."""
    x = np.array(sorted(anchors), float)
    return PchipInterpolator(x, [anchors[k] for k in x], extrapolate=True)(NATIVE_WAVELENGTH_NM)


def _brightness_family(r: np.ndarray, spread: float = 0.08, k: int = 7) -> np.ndarray:
    return np.clip(r[None, :] * (1.0 + spread * np.linspace(-1.0, 1.0, k))[:, None], 0.0, 1.0)


# --- the library ---------------------------------------------------------------------------

_LEAF = dict(n=1.5, cab=45.0, car=10.0, ant=1.0, cbrown=0.0, cw=0.012, cm=0.005)
_NEEDLE = dict(n=2.2, cab=55.0, car=13.0, ant=1.0, cbrown=0.0, cw=0.025, cm=0.022)
_PINE_TOP = dict(n=1.9, cab=35.0, car=9.0, ant=0.5, cbrown=0.0, cw=0.02, cm=0.015)
_GRASS = dict(n=1.5, cab=40.0, car=9.0, ant=0.5, cbrown=0.1, cw=0.010, cm=0.004)
_DIRT = dict(rsoil=1.0, psoil=0.85)

_ESTIMATE = "parametric (PCHIP through anchor values estimated for the class; not a measurement)"


def _leaf_material(name, params, what, cab_span):
    r, t = prospect_d(**params)
    fam_r = [prospect_d(**{**params, "cab": c})[0] for c in np.linspace(*cab_span, 7)]
    src = f"PROSPECT-D via prosail ({what}): " + ", ".join(f"{k}={v}" for k, v in params.items()) + \
        f"; family: cab {cab_span[0]}-{cab_span[1]} ug cm-2"
    return Material(name, r, src, transmittance=t, family=np.stack(fam_r))


def _build() -> dict[str, Material]:
    m: dict[str, Material] = {}

    def add(mat: Material):
        m[mat.name] = mat

    add(_leaf_material("deciduous_leaf", _LEAF, "broadleaf, summer", (30.0, 60.0)))
    add(_leaf_material("conifer_needle", _NEEDLE, "mature needle, compact structure", (40.0, 70.0)))
    add(_leaf_material("pine_top", _PINE_TOP, "young top needles, brighter", (25.0, 45.0)))
    add(_leaf_material("grass_blade", _GRASS, "late-summer grass blade", (28.0, 52.0)))

    dirt = soil(**_DIRT)
    add(Material("dirt", dirt,
                 f"prosail soil spectra, rsoil={_DIRT['rsoil']}, psoil={_DIRT['psoil']} (dry, excavated); "
                 "family: psoil 0.6-1.0, rsoil 0.85-1.15",
                 family=np.stack([soil(b, p) for b in (0.85, 1.0, 1.15) for p in (0.6, 0.8, 1.0)])))
    add(Material("soil_moist", soil(0.9, 0.3), "prosail soil spectra, rsoil=0.9, psoil=0.3 (moist)",
                 family=np.stack([soil(b, p) for b in (0.8, 0.9, 1.0) for p in (0.1, 0.3, 0.5)])))

    gr, gt = prospect_d(**_GRASS)
    lai_span = (1.5, 2.5, 3.5, 4.5)
    add(Material("grass_canopy", sail_canopy_bhr(gr, gt, dirt, 3.0, 60.0),
                 "4SAIL via prosail, bi-hemispherical reflectance: grass_blade leaves, LAI=3, mean leaf angle 60 deg, "
                 "hotspot 0.05, over dirt; family: LAI 1.5-4.5",
                 family=np.stack([sail_canopy_bhr(gr, gt, dirt, lai, 60.0) for lai in lai_span])))

    def man_made(name, anchors, what, rho_s=0.0, alpha=0.0, t=None, back=None):
        r = parametric(anchors)
        add(Material(name, r, f"{_ESTIMATE}: {what}; family: brightness +-8 %",
                     transmittance=None if t is None else np.full_like(r, t), specular_rho=rho_s,
                     specular_alpha=alpha, family=_brightness_family(r), back=back))

    man_made("white_tarp", {350: 0.10, 390: 0.25, 410: 0.55, 430: 0.68, 500: 0.72, 700: 0.74, 900: 0.72, 1100: 0.70},
             "white polyethylene tarp, TiO2 edge below 410 nm", 0.03, 0.20)
    man_made("black_tarp", {350: 0.040, 600: 0.045, 800: 0.050, 1100: 0.060},
             "black polyethylene tarp, carbon black (glossy: thesis sec. 4.1)", 0.05, 0.15)
    man_made("humvee_green", {350: 0.04, 450: 0.05, 550: 0.085, 600: 0.07, 650: 0.06, 700: 0.09, 750: 0.25, 800: 0.36,
                              900: 0.40, 1100: 0.42}, "CARC green 383-like matte paint, IR-reflective", 0.02, 0.30)
    man_made("tire", {350: 0.030, 700: 0.035, 1100: 0.045}, "carbon-black rubber tyre", 0.03, 0.25)
    man_made("humvee_tan", {350: 0.06, 400: 0.08, 500: 0.15, 600: 0.30, 700: 0.38, 800: 0.45, 1100: 0.50},
             "CARC tan 686-like matte paint", 0.02, 0.30)
    man_made("humvee_black", {350: 0.04, 700: 0.05, 800: 0.08, 1100: 0.10}, "camouflage black matte paint", 0.02, 0.30)
    man_made("camo_net", {350: 0.04, 450: 0.05, 550: 0.10, 620: 0.07, 680: 0.06, 720: 0.15, 780: 0.40, 1100: 0.45},
             "woodland camouflage net, green face (8 % transmitting fabric)", t=0.08, back="camo_net_back")
    man_made("camo_net_back", {350: 0.05, 500: 0.09, 600: 0.16, 700: 0.22, 800: 0.40, 1100: 0.45},
             "woodland camouflage net, brown face (8 % transmitting fabric)", t=0.08, back="camo_net")
    man_made("shed_wall", {350: 0.20, 420: 0.40, 500: 0.50, 600: 0.55, 800: 0.60, 1100: 0.62},
             "textured light beige vinyl siding (thesis sec. 3.2.2)", 0.02, 0.25)
    man_made("shingle_roof", {350: 0.06, 600: 0.08, 1100: 0.10}, "dark grey asphalt shingles")
    man_made("panel_black", {350: 0.04, 700: 0.04, 1100: 0.05}, "black glossy ceramic control panel", 0.06, 0.07)
    man_made("panel_gray", {350: 0.18, 500: 0.20, 800: 0.21, 1100: 0.22}, "grey glossy ceramic control panel", 0.06,
             0.07)
    man_made("panel_white", {350: 0.15, 390: 0.35, 410: 0.70, 450: 0.80, 700: 0.82, 1100: 0.80},
             "white glossy ceramic control panel, TiO2 glaze", 0.06, 0.07)
    man_made("concrete", {350: 0.15, 400: 0.20, 500: 0.27, 700: 0.33, 900: 0.36, 1100: 0.38}, "weathered concrete")
    man_made("brick_facade", {350: 0.06, 450: 0.08, 550: 0.13, 600: 0.22, 650: 0.28, 800: 0.36, 1100: 0.40},
             "red brick building facade")
    man_made("asphalt", {350: 0.05, 500: 0.07, 700: 0.09, 1100: 0.12}, "aged asphalt pavement")
    man_made("metal", {350: 0.25, 600: 0.32, 1100: 0.35}, "weathered galvanised steel", 0.25, 0.12)
    man_made("white_paint", {350: 0.10, 390: 0.25, 410: 0.60, 450: 0.75, 700: 0.78, 1100: 0.76},
             "white enamel paint (weather station, generator housing)", 0.05, 0.10)
    man_made("blackbody", {350: 0.03, 1100: 0.035}, "high-emissivity flat black coating")
    man_made("rock", {350: 0.12, 500: 0.20, 700: 0.25, 1100: 0.28}, "grey granite-like rock")
    man_made("flag_red", {350: 0.05, 550: 0.05, 580: 0.10, 610: 0.45, 650: 0.60, 800: 0.70, 1100: 0.72},
             "red dyed nylon flag")
    man_made("flag_orange", {350: 0.05, 500: 0.06, 540: 0.15, 570: 0.45, 600: 0.60, 800: 0.70, 1100: 0.72},
             "orange dyed nylon flag")
    man_made("bark", {350: 0.04, 450: 0.06, 550: 0.09, 650: 0.13, 750: 0.22, 900: 0.30, 1100: 0.34}, "tree bark")
    return m


MATERIALS: dict[str, Material] = _build()


@dataclass(frozen=True, eq=False)
class MaterialTable:
    """Materials by index (the tracer's material id) on one wavelength grid."""

    names: tuple[str, ...]
    wavelength_nm: np.ndarray
    reflectance: np.ndarray  # (m, W)
    transmittance: np.ndarray  # (m, W)
    specular_rho: np.ndarray  # (m,)
    specular_alpha: np.ndarray  # (m,)
    back_index: np.ndarray  # (m,) index of the back-face material, -1 for one-sided


def material_table(names, wavelength_nm=MODEL_WAVELENGTH_NM,
                   library: dict[str, Material] | None = None) -> MaterialTable:
    """The named materials' spectra and lobes as arrays, row i for ``names[i]``."""
    lib = MATERIALS if library is None else library
    names = tuple(names)
    missing = [n for n in names if n not in lib]
    if missing:
        raise KeyError(f"material {missing[0]!r} is not in the library (known: {', '.join(sorted(lib))})")
    wl = np.asarray(wavelength_nm, float)
    mats = [lib[n] for n in names]
    back = np.array([names.index(mt.back) if mt.back in names else -1 for mt in mats], int)
    return MaterialTable(names, wl, np.stack([mt.reflectance_at(wl) for mt in mats]),
                         np.stack([mt.transmittance_at(wl) for mt in mats]),
                         np.array([mt.specular_rho for mt in mats]), np.array([mt.specular_alpha for mt in mats]), back)


def family_curve(material: Material, z, wavelength_nm=MODEL_WAVELENGTH_NM) -> np.ndarray:
    """Synthetic family curves mean + z std ``(..., W)`` for z-scores ``z`` ``(...)``, clipped to [0, 1]."""
    fam = material.family_at(wavelength_nm)
    return clipped_curve(fam.mean(axis=0), fam.std(axis=0), z)


def clipped_curve(mean, std, z) -> np.ndarray:
    """``family_curve`` of a family's mean and std curves ``(W,)``: mean + z std ``(..., W)``, clipped to [0, 1]."""
    return np.clip(mean + np.asarray(z, float)[..., None] * std, 0.0, 1.0)


def pick_family_member(material: Material, z, band_nm) -> np.ndarray:
    """Index ``(n,)`` of the family member whose z-scores in the texture bands lie nearest ``z``.

    z : (n,) for a single-band texture or (n, b) for a b-band one, the texel's
        z-scores within its texture image; band_nm : the texture band
        wavelength(s) [nm] (b values). Each member's z-score per band is its
        reflectance's deviation from the family mean in units of the family std.
    """
    bands = np.atleast_1d(np.asarray(band_nm, float))
    fam = np.stack([np.interp(bands, NATIVE_WAVELENGTH_NM, row) for row in material.family_at(NATIVE_WAVELENGTH_NM)])
    std = fam.std(axis=0)
    member_z = (fam - fam.mean(axis=0)) / np.where(std > 0, std, 1.0)  # (k, b)
    zz = np.asarray(z, float).reshape(np.shape(z)[0] if np.ndim(z) else 1, -1)
    if zz.shape[1] != bands.size:
        raise ValueError(f"z: {zz.shape[1]} z-scores per texel for {bands.size} texture bands")
    d2 = ((zz[:, None, :] - member_z[None, :, :]) ** 2).sum(axis=-1)
    return np.argmin(d2, axis=1)
