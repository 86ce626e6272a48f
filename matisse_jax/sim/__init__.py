"""The embedded geometric stand-in for the generator: meshes and voxel grids."""
