"""File formats the engine reads and writes (numpy only)."""

from .obj import ObjMesh, read_obj, write_obj

__all__ = ["ObjMesh", "read_obj", "write_obj"]
