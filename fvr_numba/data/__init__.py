"""The built-in demo volume (see README.md here); load it with fvr_numba.io.load_demo()."""
