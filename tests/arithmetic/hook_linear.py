"""A loss hook for plain safetensors checkpoints holding one linear policy `w` [A, S]: action ≈ w·state."""



def linear_loss(state, batches, context):
    """Mean squared error of the first action of each chunk; differentiable in state["w"]."""
    total = 0.0
    for batch, noise in zip(batches, context.noise):
        assert noise is not None and noise.shape == batch["action"].shape  # chi0's fixed noise is handed over
        pred = batch["observation.state"] @ state["w"].T
        total = total + ((pred - batch["action"][:, 0]) ** 2).mean()
    return total / len(batches)


def float_loss(state, batches, context):
    """The same loss as a plain float (no gradient)."""
    return float(linear_loss(state, batches, context).detach())
