"""Synthetic RGB-D data: object catalogues, a scene renderer and a BOP writer."""
