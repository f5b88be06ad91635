# No viewer (the default): nothing is logged and rerun is not imported.
name: none
