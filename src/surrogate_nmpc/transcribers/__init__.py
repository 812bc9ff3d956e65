"""Built-in transcribers: optimal control problem -> NLP."""
