"""Dataset root: formats, loaders, validation, featurizing (see DESIGN.md section 1)."""
