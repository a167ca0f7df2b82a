"""The wire: key expressions, message types, their encoding and JSON Schemas (single-plant and fleet)."""
