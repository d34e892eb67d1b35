"""Test and benchmark material that does not ship in the package: the stand-in env and lock-step peers
(``doubles``), and synthetic LiDAR scenes with ground truth (``scenes``). Benchmarks import it with
``tests/`` on ``sys.path``."""

TOY_ENV_ID = "aerotwin-test/Toy-v0"


def register_toy_env() -> str:
    """Register the stand-in env with gymnasium under :data:`TOY_ENV_ID` (idempotent); returns the id."""
    import gymnasium

    if TOY_ENV_ID not in gymnasium.registry:
        gymnasium.register(id=TOY_ENV_ID, entry_point="support.doubles:ToyExploreEnv")
    return TOY_ENV_ID
