"""Generated protobuf modules (run `make schemas` after editing a .proto file)."""
