"""Property-based tests (hypothesis): parsers, numerics and the API schema (schemathesis)."""
