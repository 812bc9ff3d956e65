"""Built-in surrogates: physics-informed FNN (`pinn`) and CNN (`picnn`), their training, files and checks."""
