"""Save a served recipe as an expression preset or a one-row design (the explorer's Save buttons).

* ``kind = "preset"``: the request's expression, resolved on the face's rig tokens, becomes preset
  ``name`` in ``<project>/presets.toml`` (:func:`pipeline.model.facs.save_presets`; the file's
  other presets are kept, one of the same name replaced). The server reads that file for every
  request, so ``expression = "<name>"`` renders the saved expression at once.
* ``kind = "design"``: ``<project>/designs/<name>.toml``, a design (:mod:`pipeline.render.design`)
  with one level per factor -- the face, the expression (its exact weights), the gaze (angles or
  target; ``"camera"`` becomes the camera's position as a target), the view and the render
  settings -- that ``facestim render designs/<name>.toml --project DIR`` renders. It is read back
  with :func:`pipeline.render.design.load_design` before the answer (the round trip). A recipe
  with an identity mix (``blend``) or a rig-basis identity (``identity``) is refused: a design row
  names a rigged face; the refusal gives the ``facestim face --coefficients`` line that makes the
  basis identity a real face.

Both are written atomically; the answer names the file and what was saved.
"""

from __future__ import annotations

import json
from collections.abc import Mapping

from pipeline.atomic import atomic_write_bytes
from pipeline.errors import ExpressionError, InputError
from pipeline.serve.engine import Engine, RequestError, parse_request

KINDS = ("preset", "design")


def _toml(value) -> str:
    """A TOML value of a str, number or list of numbers (JSON's forms are TOML's for these)."""
    return json.dumps(value)


def expression_weights(engine: Engine, request) -> dict[str, float]:
    """token -> weight of the request's expression on its face's rig tokens."""
    from pipeline.model.facs import resolve

    face = engine._face(request.face)
    spec = request.expression if isinstance(request.expression, str) else dict(request.expression)
    try:
        return resolve(spec, face.rigs.tokens, presets=engine.presets())
    except ExpressionError as exc:
        raise RequestError(f"expression: {exc.problem}") from None


def identity_refusal(engine: Engine, request) -> str:
    """Why a design cannot hold an identity from the rig basis, and the commands that make it a
    real face: its coefficients (sex / age folded in) for ``facestim face --coefficients``."""
    shape, sex, age = request.identity
    try:
        c = engine.basis.coefficients(shape, sex, age) if engine.basis is not None else list(shape)
    except ValueError as exc:
        raise RequestError(f"identity: {exc}") from None
    values = ",".join(f"{v:.4g}" for v in c)
    return ("a design row names a face with a rig, and an identity from the rig basis has none: make it one with "
            f"facestim face --name NAME --coefficients \"shape={values}\" and facestim rig --face NAME, "
            "or save the expression as a preset")


def design_toml(engine: Engine, name: str, request) -> str:
    """The text of a one-row design holding ``request`` (module docstring)."""
    from pipeline.model.facs import preset_from_weights
    from pipeline.render.design import View
    from pipeline.usd import stimulus_layer as sl

    if request.blend:
        raise RequestError("a design row names a face with a rig, and an identity mix has none: make the mix a "
                           "face (facestim face) and rig it (facestim rig), or save the expression as a preset")
    if request.identity:
        raise RequestError(identity_refusal(engine, request))
    weights = expression_weights(engine, request)
    spec = preset_from_weights("saved", weights).spec if weights else "neutral"
    lines = [f"# saved by facestim serve from the explorer: {json.dumps(request.recipe())}",
             f"name = {_toml(name)}", f"identities = [{_toml(request.face)}]", "", "[expressions]",
             f"expression = {_toml(spec)}"]
    if request.gaze is not None:
        if request.gaze == "camera":
            face = engine._face(request.face)
            camera = sl.camera_matrix(face.design, View("request", *request.view), face.rigs)
            gaze = {"target": [round(float(v), 6) for v in camera[3, :3]]}
        else:
            gaze = {k: list(v) if isinstance(v, tuple) else v for k, v in request.gaze}
        lines += ["", "[gaze]", "gaze = {" + ", ".join(f"{k} = {_toml(v)}" for k, v in gaze.items()) + "}"]
    azimuth, elevation, distance = request.view
    view = {"azimuth": azimuth, "elevation": elevation, **({"distance": distance} if distance is not None else {})}
    lines += ["", "[views]", "view = {" + ", ".join(f"{k} = {_toml(v)}" for k, v in view.items()) + "}", "",
              "[render]", f"resolution = [{request.width}, {request.height}]", f"spp = {request.spp}",
              f"seed = {request.seed}", f"quality = {_toml(request.quality)}", ""]
    return "\n".join(lines)


def save_recipe(engine: Engine, body) -> dict:
    """Save ``body`` = {"kind", "name", "recipe"} (module docstring); the answer: kind, name,
    path and, for a preset its spec, for a design its row and expression weights."""
    from pipeline.model.facs import Preset, load_presets, preset_from_weights, save_presets
    from pipeline.project import check_name
    from pipeline.render.design import DesignError, load_design

    if not isinstance(body, Mapping) or set(body) - {"kind", "name", "recipe"}:
        raise RequestError("a save request is {\"kind\": \"preset\" | \"design\", \"name\": ..., \"recipe\": {...}}")
    kind, name = body.get("kind"), body.get("name")
    if kind not in KINDS:
        raise RequestError(f"save kind {kind!r} is not one of {', '.join(KINDS)}")
    request = parse_request(body.get("recipe"))
    if kind == "preset":
        weights = expression_weights(engine, request)
        try:
            preset = preset_from_weights(name, weights, "saved from the facestim explorer")
        except ExpressionError as exc:
            raise RequestError(exc.problem) from None
        if not weights:
            preset = Preset(preset.name, "neutral", preset.description)
        path = engine.presets_path
        try:
            existing = load_presets(path) if path.is_file() else {}
        except ExpressionError as exc:
            raise RequestError(exc.problem, exc.path) from None
        existing[preset.name] = preset
        save_presets(path, existing.values())
        return {"kind": kind, "name": preset.name, "path": str(path), "spec": preset.spec}
    try:
        check_name(name if isinstance(name, str) else repr(name), "design name")
    except InputError as exc:
        raise RequestError(exc.problem) from None
    path = engine.project.root / "designs" / f"{name}.toml"
    text = design_toml(engine, name, request)
    atomic_write_bytes(path, text.encode("utf-8"))
    try:
        design = load_design(path)
    except DesignError as exc:  # a bug: what was written must read back
        raise RequestError(f"the saved design does not read back: {exc}") from None
    row = design.rows()[0]
    return {"kind": kind, "name": name, "path": str(path), "row": row.levels(),
            "weights": dict(design.expressions[row.expression].weights)}
