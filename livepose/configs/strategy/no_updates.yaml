# Integrate new bundles, ignore every pose update (lower bound). Updates are logged as `skipped`.
name: no_updates
