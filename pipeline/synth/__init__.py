"""The synthetic MMAUD world: scene, drone flights and sensor models (pure numpy)."""
