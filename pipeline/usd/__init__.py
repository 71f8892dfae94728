"""USD authoring for facestim: layers, prim paths, numpy <-> Vt, validation, stage layers.

With ``pipeline.stages`` this is the only package that imports pxr. Importing it registers
the faceStim schema plugin (see :mod:`pipeline.usd.plugin`), which must happen before
anything else touches ``Usd.SchemaRegistry``.
"""

from pipeline.usd.plugin import register_schemas

register_schemas()

__all__ = ["register_schemas"]
