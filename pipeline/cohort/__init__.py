"""The demo-data generator: seeded virtual subjects and their virtual scans.

* ``hm08_head``: the head-and-neck template cut from the MakeHuman hm08 base mesh and the
  geometric rules that fix its landmark vertices;
* ``subjects``: the cohort's subjects (hm08 targets) with their procedural skin albedo;
* ``rangefinder``: the virtual structured-light range finder that scans them;
* ``writer``: writes the cohort as a scans folder (the input of ``facestim scan``).

This is a producer of example input only: the maths packages (``pipeline.geometry``,
``pipeline.model``) never import it (enforced by ``tests/test_layering.py``).
"""
