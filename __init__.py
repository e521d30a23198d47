"""simvodis-data: installed as the package simvodis_data (pyproject.toml maps this folder to it)."""
