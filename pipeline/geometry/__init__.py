"""Geometry processing on triangle meshes: pure array functions, one op per module.

Imports only ``pipeline.structures`` and ``pipeline.conventions`` (plus numpy/torch/scipy and
geometry libraries). Modules: ``mesh_ops`` (normals, areas, edges, adjacency) and the ones
named after the op they own (geodesics, sampling, cotangent weights, remeshing, ...).
"""
