"""The perturbed plant m*x'' = u + xi, as pure models and as a separate process on the bus."""
