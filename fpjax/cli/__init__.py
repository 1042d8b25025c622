"""Hydra command-line layer. Nothing in fpjax's numerical core imports Hydra; only this package."""
