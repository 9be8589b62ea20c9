"""Reconstruction: frames from a video or an image folder, pycolmap SfM, alignment, mesh, build-city."""
