"""Coverage-guided fuzz targets for the point-cloud parsers (atheris / libFuzzer); see tests/fuzz/README.md."""
