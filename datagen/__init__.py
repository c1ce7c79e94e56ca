"""graspforge dataset generation: meshes -> stable poses -> grasps -> robust labels -> crops -> shards."""

__version__ = "0.1.0"
