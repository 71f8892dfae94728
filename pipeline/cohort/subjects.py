"""The default cohort: seeded virtual subjects built from MakeHuman hm08 targets (CC0).

Shape. Each subject is the hm08 base mesh plus, as in MakeHuman's own macro modifiers,
  * ethnicity x sex x age targets ``macrodetails/<ethnicity>-<female|male>-<child|young|old>``
    weighted by (ethnicity share) x (sex weight) x (age weight), with MakeHuman's age mapping
    (1 y -> 0, 11 y -> 0.1875, 25 y -> 0.5, 90 y -> 1) and linear interpolation between the
    child / young / old targets;
  * the ``universal-<sex>-<age>-<muscle>-<weight>`` targets for muscle and body weight
    (each drawn N(0.5, 0.1), MakeHuman's 0-1 range), which change face fullness;
  * individual variation: every face-detail modifier (nose, mouth, eyes, chin, cheeks, forehead,
    brows, head shape, ears) drawn N(0, ``detail_sd``) and clipped to MakeHuman's range [-1, 1]
    (negative values weight the ``-decr`` target, positive the ``-incr`` one); left/right pairs
    share one value plus a small asymmetry; one head-shape target (oval, round, ...) gets U(0, 0.4).
Only the head-and-neck template (``hm08_head``) is kept, in mm, translated so the midpoint of the
two eyeball centres is the origin (Y up, face toward +Z).

Texture (documented choice: procedural, driven by the mpfb2 skin region masks in UV space):
linear albedo = skin tone (a mix of per-ethnicity base tones, weighted like the shape, times a
per-subject lightness and redness) modulated by low-frequency blotch noise; the ``lips`` mask
blends toward a per-subject lip colour, ``eyelids`` darkens slightly, ``ears`` reddens; eyebrows
are painted where a per-vertex brow weight (a band above each upper lid, from the landmarks)
lands in UV space. Eyeballs get per-vertex colours: sclera, a brown/hazel iris disc and a dark
pupil (dark enough for a structured-light scanner to drop it out, as real ones do).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy.interpolate import griddata
from scipy.ndimage import gaussian_filter, zoom

from pipeline.assets.makehuman import MakeHumanAssets
from pipeline.cohort.config import CohortConfig
from pipeline.cohort.hm08_head import PART_EYE_L, PART_EYE_R, PART_SKIN, HeadTemplate, head_template
from pipeline.errors import InputError
from pipeline.geometry.mesh import TexturedMesh

DETAIL_FOLDERS = ("nose", "mouth", "eyes", "chin", "cheek", "forehead", "eyebrows", "head", "ears")
#: head targets that are not face-shape detail (age, fat, placement) and are left alone
_SKIPPED_HEAD = ("head/head-age", "head/head-fat", "head/head-trans", "head/head-angle")
HEAD_SHAPES = ("oval", "round", "square", "rectangular", "triangular", "invertedtriangular", "diamond")
#: linear Rec.709 base skin albedo per ethnicity (from typical sRGB skin swatches, decoded)
SKIN_TONES = {"african": (0.26, 0.13, 0.07), "asian": (0.62, 0.40, 0.27), "caucasian": (0.70, 0.46, 0.36)}
LIP_TONE = (0.42, 0.14, 0.12)
BROW_TONE = (0.035, 0.025, 0.02)




@dataclass
class Subject:
    """One virtual subject. ``mesh`` is the ground-truth head (template topology, mm)."""

    subject_id: str
    sex: str
    age_years: float
    ethnicity: dict[str, float]
    seed: tuple[int, int]
    modifiers: dict[str, float]
    mesh: TexturedMesh
    landmarks: dict[str, np.ndarray]
    skin: dict[str, float] = field(default_factory=dict)


def age_value(years: float) -> float:
    """MakeHuman's age slider value (0-1) for an age in years."""
    if years < 11.0:
        return (years - 1.0) / 10.0 * 0.1875
    if years < 25.0:
        return 0.1875 + (years - 11.0) / 14.0 * 0.3125
    return 0.5 + (years - 25.0) / 65.0 * 0.5


def age_weights(years: float) -> dict[str, float]:
    """Weights of the baby / child / young / old targets for an age in years."""
    v = age_value(years)
    if v < 0.1875:
        f = v / 0.1875
        return {"baby": 1 - f, "child": f}
    if v < 0.5:
        f = (v - 0.1875) / 0.3125
        return {"child": 1 - f, "young": f}
    f = (v - 0.5) / 0.5
    return {"young": 1 - f, "old": f}


class _TargetBank:
    """Face-detail modifiers and their targets restricted to the template's vertices."""

    def __init__(self, assets: MakeHumanAssets, template: HeadTemplate):
        self.assets = assets
        self.template = template
        self._dense: dict[str, np.ndarray] = {}
        names = [n for f in DETAIL_FOLDERS for n in assets.target_names(f)]
        pairs: dict[str, dict[str, str]] = {}
        for n in names:
            if n.startswith(_SKIPPED_HEAD):
                continue
            stem, _, end = n.rpartition("-")
            pairs.setdefault(stem, {})[end] = n
        # (negative, positive) ends sort alphabetically: decr/incr, down/up, in/out, backward/forward,
        # concave/convex, compress/uncompress
        self.pair_modifiers = {s: tuple(d[e] for e in sorted(d)) for s, d in sorted(pairs.items()) if len(d) == 2}
        self.head_shapes = [f"head/head-{s}" for s in HEAD_SHAPES if f"head/head-{s}" in names]

    def dense(self, name: str) -> np.ndarray:
        """(n_template, 3) mm offsets of target ``name``."""
        if name not in self._dense:
            index, delta = self.assets.target(name)
            out = np.zeros((len(self.template.base_ids), 3))
            pos = np.searchsorted(self.template.base_ids, index)
            pos = np.clip(pos, 0, len(self.template.base_ids) - 1)
            hit = self.template.base_ids[pos] == index
            out[pos[hit]] = delta[hit]
            self._dense[name] = out
        return self._dense[name]


@lru_cache(maxsize=2)
def _bank(assets: MakeHumanAssets) -> _TargetBank:
    return _TargetBank(assets, head_template(assets))


def _macro_offsets(bank: _TargetBank, sex_value: float, years: float, ethnicity: dict[str, float],
                   muscle: float, weight: float) -> np.ndarray:
    sexes = {"female": 1.0 - sex_value, "male": sex_value}
    ages = age_weights(years)
    total = np.zeros((len(bank.template.base_ids), 3))
    for eth, we in ethnicity.items():
        for sex, ws in sexes.items():
            for age, wa in ages.items():
                if we * ws * wa > 0 and age != "baby":
                    total += we * ws * wa * bank.dense(f"macrodetails/{eth}-{sex}-{age}")
    levels = lambda v, lo, hi: {lo: 1 - 2 * v, "average": 2 * v} if v < 0.5 else {"average": 2 - 2 * v, hi: 2 * v - 1}  # noqa: E731
    for sex, ws in sexes.items():
        for age, wa in ages.items():
            if age == "baby" or ws * wa == 0:
                continue
            for m, wm in levels(muscle, "min", "max").items():
                for w, ww in levels(weight, "min", "max").items():
                    if m == "average" and w == "average" or ws * wa * wm * ww == 0:
                        continue
                    total += ws * wa * wm * ww * bank.dense(
                        f"macrodetails/universal-{sex}-{age}-{m}muscle-{w}weight")
    return total


def _draw_modifiers(bank: _TargetBank, rng: np.random.Generator, sd: float) -> dict[str, float]:
    """Modifier values: stem -> value in [-1, 1]; head shape name -> weight in [0, 0.4]."""
    values: dict[str, float] = {}
    shared: dict[str, float] = {}
    for stem in bank.pair_modifiers:
        folder, _, rest = stem.partition("/")
        side = rest[:2] if rest[:2] in ("l-", "r-") else ""
        key = folder + "/" + rest[2:] if side else stem
        if key not in shared:
            shared[key] = rng.normal(0.0, sd)
        asym = rng.normal(0.0, 0.2 * sd) if side else 0.0
        values[stem] = float(np.clip(shared[key] + asym, -1.0, 1.0))
    shape = bank.head_shapes[int(rng.integers(len(bank.head_shapes)))]
    values[shape] = float(rng.uniform(0.0, 0.4))
    return values


def _detail_offsets(bank: _TargetBank, values: dict[str, float]) -> np.ndarray:
    total = np.zeros((len(bank.template.base_ids), 3))
    for stem, v in values.items():
        if stem in bank.pair_modifiers:
            decr, incr = bank.pair_modifiers[stem]
            total += abs(v) * bank.dense(incr if v > 0 else decr)
        else:
            total += v * bank.dense(stem)
    return total


def _noise(rng: np.random.Generator, size: int, cells: int, sigma: float) -> np.ndarray:
    """Smooth zero-mean unit-SD noise field (size, size) from a (cells, cells) random grid."""
    field_ = gaussian_filter(rng.standard_normal((cells, cells)), sigma, mode="wrap")
    field_ = zoom(field_, size / cells, order=1)[:size, :size]
    return (field_ - field_.mean()) / (field_.std() + 1e-12)


@lru_cache(maxsize=2)
def _masks(assets: MakeHumanAssets, size: int) -> dict[str, np.ndarray]:
    return {m: assets.mask(m, size) for m in ("lips", "eyelids", "ears")}


@lru_cache(maxsize=2)
def _brow_mask(assets: MakeHumanAssets, size: int) -> np.ndarray:
    """(size, size) float32 brow weight in UV space, from a per-vertex band above each upper lid."""
    t = head_template(assets)
    V = assets.base.vertices[t.base_ids]
    weight = np.zeros(len(V))
    for side in ("l", "r"):
        inner, mid, outer = (V[t.landmark_ids[f"brow_{p}_{side}"]] for p in ("inner", "mid", "outer"))
        xs = np.array([inner[0], mid[0], outer[0]])
        order = np.argsort(xs)
        centre_y = np.interp(V[:, 0], xs[order], np.array([inner[1], mid[1], outer[1]])[order])
        within_x = (V[:, 0] - xs.min()) * (V[:, 0] - xs.max()) <= 0
        band = np.exp(-0.5 * ((V[:, 1] - centre_y) / 3.0) ** 2) * within_x * (V[:, 2] > inner[2] - 25)
        weight = np.maximum(weight, band)
    skin = t.part == PART_SKIN
    corners_v = t.faces[skin].ravel()
    corners_uv = t.uv[t.uv_faces[skin].ravel()]
    grid = (np.stack(np.meshgrid(np.arange(size), np.arange(size)), -1) + 0.5) / size
    uv_grid = np.stack([grid[..., 0], 1.0 - grid[..., 1]], -1).reshape(-1, 2)
    sel = weight[corners_v] > 1e-3
    pad = corners_uv[~sel][::7]
    pts = np.concatenate([corners_uv[sel], pad])
    vals = np.concatenate([weight[corners_v][sel], np.zeros(len(pad))])
    mask = griddata(pts, vals, uv_grid, method="linear", fill_value=0.0).reshape(size, size)
    return gaussian_filter(mask, 0.6).astype(np.float32)


def _skin_texture(assets: MakeHumanAssets, rng: np.random.Generator, ethnicity: dict[str, float],
                  sex: str, size: int) -> tuple[np.ndarray, dict[str, float]]:
    tone = sum(np.array(SKIN_TONES[e]) * w for e, w in ethnicity.items())
    lightness = float(np.exp(rng.normal(0.0, 0.12)))
    redness = float(rng.normal(0.0, 0.04))
    base = tone * lightness * np.array([1.0 + redness, 1.0 - 0.5 * redness, 1.0 - redness])
    blotch = 1.0 + 0.05 * _noise(rng, size, 32, 1.5)[..., None] + 0.02 * _noise(rng, size, 128, 1.0)[..., None]
    tex = base[None, None, :] * blotch
    masks = _masks(assets, size)
    lip = np.array(LIP_TONE) * float(np.exp(rng.normal(0.0, 0.15))) * (0.8 if sex == "male" else 1.0)
    lip_strength = float(rng.uniform(0.55, 0.85))
    tex = tex * (1 - lip_strength * masks["lips"][..., None]) + lip * lip_strength * masks["lips"][..., None]
    tex *= 1.0 - 0.12 * masks["eyelids"][..., None]
    tex *= 1.0 + 0.08 * masks["ears"][..., None] * np.array([1.0, -0.5, -0.5])
    brow_strength = float(rng.uniform(0.5, 0.9)) * (1.1 if sex == "male" else 1.0)
    brow = np.clip(_brow_mask(assets, size) * brow_strength, 0.0, 1.0)[..., None]
    tex = tex * (1 - brow) + np.array(BROW_TONE) * brow
    params = {"lightness": lightness, "redness": redness, "lip_strength": lip_strength,
              "brow_strength": brow_strength}
    return np.clip(tex, 0.0, 1.0).astype(np.float32), params


def _eye_colours(vertices: np.ndarray, template: HeadTemplate, rng: np.random.Generator) -> np.ndarray:
    colours = np.zeros((len(vertices), 3), np.float32)
    colours[:] = 0.5
    iris = np.array([0.09, 0.045, 0.02]) * float(np.exp(rng.normal(0.0, 0.3)))
    for part in (PART_EYE_R, PART_EYE_L):
        mask = template.eye_vertex_mask(part)
        p = vertices[mask]
        c = p.mean(axis=0)
        r = np.linalg.norm(p - c, axis=1).mean()
        cos = (p - c)[:, 2] / r  # the eyeball looks down +Z
        col = np.tile([0.70, 0.66, 0.60], (len(p), 1))
        col[cos > np.cos(np.radians(24))] = iris
        col[cos > np.cos(np.radians(10))] = [0.008, 0.008, 0.008]
        colours[mask] = col
    return colours


def generate_subject(assets: MakeHumanAssets, config: CohortConfig, index: int) -> Subject:
    """Subject number ``index`` (0-based) of the cohort ``config`` describes."""
    sexes = [sex for sex, count in config.groups for _ in range(count)]
    if not 0 <= index < len(sexes):
        raise InputError(f"subject index {index} is outside the cohort of {len(sexes)}")
    sex = sexes[index]
    rng = np.random.default_rng((config.seed, index))
    bank = _bank(assets)
    template = bank.template
    years = float(rng.uniform(*config.age_years))
    muscle = float(np.clip(rng.normal(0.5, 0.1), 0, 1))
    weight = float(np.clip(rng.normal(0.5, 0.1), 0, 1))
    ethnicity = dict(config.ethnicity)
    modifiers = _draw_modifiers(bank, rng, config.detail_sd)
    vertices = assets.base.vertices[template.base_ids].copy()
    vertices += _macro_offsets(bank, 1.0 if sex == "male" else 0.0, years, ethnicity, muscle, weight)
    vertices += _detail_offsets(bank, modifiers)
    eyes = [vertices[template.eye_vertex_mask(p)].mean(axis=0) for p in (PART_EYE_R, PART_EYE_L)]
    vertices -= 0.5 * (eyes[0] + eyes[1])
    texture, skin = _skin_texture(assets, rng, ethnicity, sex, config.texture_size)
    subject_id = f"s{index + 1:03d}"
    mesh = TexturedMesh(vertices=vertices, faces=template.faces,
                        vertex_colors=_eye_colours(vertices, template, rng), uv=template.uv,
                        uv_faces=template.uv_faces, texture=texture, name=subject_id)
    landmarks = {n: vertices[i].copy() for n, i in template.landmark_ids.items()}
    modifiers = {**modifiers, "macro/muscle": muscle, "macro/weight": weight}
    return Subject(subject_id, sex, years, ethnicity, (config.seed, index), modifiers, mesh, landmarks, skin)
