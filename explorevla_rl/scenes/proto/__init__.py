"""Protobuf schemas of the scene-log training channels, built at runtime (no generated code)."""
