"""Policy server and client, wire-compatible with openpi."""
