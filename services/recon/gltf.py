"""GLB export of meshes for game engines (Unreal, Unity, Godot, Blender), geo-referenced.

The writer lives in the shared core (``aerotwin.core.gltf``: frames, precision, validity and extras
are documented there), because the processor's ``aerotwin export --format 3dtiles`` writes the same
GLBs; recon uses it through this module.
"""

from __future__ import annotations

from aerotwin.core.gltf import ENU_TO_GLTF, DegenerateMesh, glb_bytes, read_glb, write_glb

__all__ = ["ENU_TO_GLTF", "DegenerateMesh", "glb_bytes", "read_glb", "write_glb"]
