"""Small inline USD stages for the render tests (mm, Y up): cameras, meshes, materials, lights."""

from __future__ import annotations

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade

from pipeline.usd import convert


def new_stage() -> Usd.Stage:
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageMetersPerUnit(stage, 0.001)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    return stage


def add_camera(stage, path="/Camera", translate=(0.0, 0.0, 500.0), rotate=(0.0, 0.0, 0.0), focal=50.0,
               aperture=(36.0, 36.0), offset=(0.0, 0.0), clipping=(1.0, 10000.0)) -> UsdGeom.Camera:
    cam = UsdGeom.Camera.Define(stage, path)
    cam.CreateFocalLengthAttr(focal)
    cam.CreateHorizontalApertureAttr(aperture[0])
    cam.CreateVerticalApertureAttr(aperture[1])
    cam.CreateHorizontalApertureOffsetAttr(offset[0])
    cam.CreateVerticalApertureOffsetAttr(offset[1])
    cam.CreateClippingRangeAttr(Gf.Vec2f(*clipping))
    api = UsdGeom.XformCommonAPI(cam)
    api.SetTranslate(Gf.Vec3d(*translate))
    api.SetRotate(Gf.Vec3f(*rotate))
    return cam


def uv_sphere(radius=1.0, rings=12, segments=24, centre=(0.0, 0.0, 0.0)):
    """(points (n, 3), triangles (m, 3) counter-clockwise seen from outside, uv (n, 2))."""
    from pipeline.render.bridge import sphere_mesh

    points, faces, uv = sphere_mesh(radius, rings, segments)
    return points + np.asarray(centre), faces, uv


def quad(width, height, z=0.0):
    """A quad in the plane z facing +Z: (points, triangles, uv)."""
    w, h = width / 2, height / 2
    points = np.array([[-w, -h, z], [w, -h, z], [w, h, z], [-w, h, z]], float)
    return points, np.array([[0, 1, 2], [0, 2, 3]]), np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)


def add_mesh(stage, path, points, triangles, uv=None, material=None, translate=None) -> UsdGeom.Mesh:
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(convert.vec3f_array(points))
    mesh.CreateFaceVertexCountsAttr(convert.int_array(np.full(len(triangles), 3)))
    mesh.CreateFaceVertexIndicesAttr(convert.int_array(np.asarray(triangles).ravel()))
    if uv is not None:
        st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex)
        st.Set([Gf.Vec2f(*map(float, v)) for v in uv])
    if translate is not None:
        UsdGeom.XformCommonAPI(mesh).SetTranslate(Gf.Vec3d(*translate))
    if material is not None:
        UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
    return mesh


def add_material(stage, path, diffuse=(0.5, 0.5, 0.5), texture=None, opacity=None, ior=None, roughness=None,
                 emissive=None, colour_space="sRGB") -> UsdShade.Material:
    material = UsdShade.Material.Define(stage, path)
    surface = UsdShade.Shader.Define(stage, f"{path}/PreviewSurface")
    surface.CreateIdAttr("UsdPreviewSurface")
    t = Sdf.ValueTypeNames
    if texture is not None:
        tex = UsdShade.Shader.Define(stage, f"{path}/Texture")
        tex.CreateIdAttr("UsdUVTexture")
        tex.CreateInput("file", t.Asset).Set(Sdf.AssetPath(str(texture)))
        tex.CreateInput("sourceColorSpace", t.Token).Set(colour_space)
        reader = UsdShade.Shader.Define(stage, f"{path}/StReader")
        reader.CreateIdAttr("UsdPrimvarReader_float2")
        reader.CreateInput("varname", t.String).Set("st")
        tex.CreateInput("st", t.Float2).ConnectToSource(reader.CreateOutput("result", t.Float2))
        surface.CreateInput("diffuseColor", t.Color3f).ConnectToSource(tex.CreateOutput("rgb", t.Float3))
    else:
        surface.CreateInput("diffuseColor", t.Color3f).Set(Gf.Vec3f(*diffuse))
    for name, value in (("opacity", opacity), ("ior", ior), ("roughness", roughness)):
        if value is not None:
            surface.CreateInput(name, t.Float).Set(float(value))
    if emissive is not None:
        surface.CreateInput("emissiveColor", t.Color3f).Set(Gf.Vec3f(*emissive))
    material.CreateSurfaceOutput().ConnectToSource(surface.CreateOutput("surface", t.Token))
    return material


def add_rect_light(stage, path="/Lights/Key", size=(200.0, 200.0), intensity=1.0, exposure=0.0, colour=(1, 1, 1),
                   translate=(0.0, 0.0, 400.0), rotate=(0.0, 0.0, 0.0), normalize=False) -> UsdLux.RectLight:
    light = UsdLux.RectLight.Define(stage, path)
    light.CreateWidthAttr(size[0])
    light.CreateHeightAttr(size[1])
    light.CreateIntensityAttr(intensity)
    light.CreateExposureAttr(exposure)
    light.CreateColorAttr(Gf.Vec3f(*colour))
    light.CreateNormalizeAttr(normalize)
    api = UsdGeom.XformCommonAPI(light)
    api.SetTranslate(Gf.Vec3d(*translate))
    api.SetRotate(Gf.Vec3f(*rotate))
    return light
