"""Inspect: QA checks, previews, statistics and pictures of assets, poses and renders."""
