"""Built-in NLP backends."""
