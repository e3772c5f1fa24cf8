"""Message schemas and key expressions: the one definition of every stream."""
