"""Mesh folders for builds: importing the meshes pybullet and robosuite ship (`sources`),
procedural objects of controlled complexity (`synth`), a picture of a folder (`show`)."""
