"""Built-in embeddings: how a step model enters the NLP."""
