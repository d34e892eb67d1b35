"""The reconstructor (docs/design.md §4.8–4.10): oriented normals, WLOP and screened Poisson per tile."""
