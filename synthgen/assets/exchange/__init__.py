"""Mesh file readers, one module per format (the layout of trimesh's exchange/ package).

`load.read_mesh_file` is the entry point: `formats` checks that a file's content matches
its suffix, `obj_gltf`, `ply` and `usd` turn the file into `parts.Part`s (vertices in
source units, world frame, with their colour), `parts.merge_parts` joins them into one
AssetMesh, and `load` scales it to metres.

Colour rules, all formats:
    - Several parts (meshes, primitives, materials) are concatenated into one mesh, each
      with its world (scene-graph) transform applied.
    - One texture shared by every part is kept as the asset's texture with per-vertex UVs
      (vertices are split along UV seams). Otherwise, when the parts carry several
      textures, or textured and untextured parts are mixed, every part is baked to vertex
      colours: textures are sampled (bilinear) at the vertex UVs, constant material
      colours are copied; a part without any colour gets grey 180. Baking keeps only as
      much texture detail as there are vertices.
    - Colours are sRGB uint8. glTF base colour factors and COLOR_0, and USD displayColor /
      diffuseColor values, are linear by their specs and are converted to sRGB; PLY and
      OBJ vertex colours and OBJ Kd are taken as sRGB. Alpha is dropped.
"""
