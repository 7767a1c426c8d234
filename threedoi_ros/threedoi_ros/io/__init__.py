"""Files: atomic writes, image and depth files, and predictions as plain data."""
