"""Shared model-based coding core: the Candide-3 model, Eq. (2)-(6), projection, warp, renderer, quality."""
