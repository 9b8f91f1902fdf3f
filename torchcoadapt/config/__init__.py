"""The configuration: typed schemas and their validation, block protocols, composition with Hydra."""
