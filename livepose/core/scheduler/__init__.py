"""Keyframes, bundles, the update filter, strategies and the live session API."""
