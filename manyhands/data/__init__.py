"""File formats of manyhands, each with a schema name and version: episodes, landmark streams."""
