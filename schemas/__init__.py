"""Message schemas and the topic registry of tsc-twin.

`schemas.topics` is the one place that says which key carries which message type.
`schemas.gen` holds code generated from `schemas/proto/*.proto` by `make schemas`.
"""
