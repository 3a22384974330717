"""Configuration files (YAML, imported as ``vio_configs``): every option is documented in
place with its unit. ``load_config(name_or_path, overrides)`` returns a plain dict."""
