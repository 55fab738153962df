"""Watching a queue: status, logs, progress, TensorBoard export and videos. They return data; the CLI prints."""
