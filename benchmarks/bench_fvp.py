"""TRPO's Fisher-vector product three ways, on the policy CNN and 80 observations (4 envs x 20
steps, one generator batch) and 16 (every 5th of them, TRPOConfig.fvp_subsample's default):

    python benchmarks/bench_fvp.py [--obs 80 16]

1. ``models.trpo.fisher_vector_product`` (what TRPO uses): Gauss-Newton ``J^T M J v`` with
   ``torch.func.jvp`` and ``vjp`` (and the bench's own copy of it, as a check).
2. The KL gradient built once with its graph, one backward pass through it per product (what
   TRPO used before).
3. The same with ``torch.func.linearize`` (its one-off trace timed apart).

It also prints a forward + backward pass for scale, and checks that the three agree.
"""

from __future__ import annotations

import argparse
import time

import torch
from torch.func import functional_call, jvp, linearize, vjp

from models.configs import TRPOConfig
from models.trpo import TRPOLearner, fisher_vector_product


def ms(fn, seconds: float = 3.0) -> float:
    fn()
    n, t = 0, time.perf_counter()
    while time.perf_counter() - t < seconds:
        fn()
        n += 1
    return (time.perf_counter() - t) / n * 1e3


def main() -> None:
    torch.set_num_threads(2)  # as bench_gail.py
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--obs", type=int, nargs="+", default=[80, 16], help="batch sizes to time")
    for size in ap.parse_args().obs:
        one_size(size)


def one_size(size: int) -> None:
    torch.manual_seed(0)
    net = TRPOLearner(TRPOConfig(), torch.device("cpu")).policy
    obs = torch.randint(0, 256, (size, 4, 84, 84), dtype=torch.uint8)
    mask = torch.ones(size)
    with torch.no_grad():
        old_logits = net(obs)
    params = {n: p.detach() for n, p in net.named_parameters()}
    names = list(params)
    p_old = torch.softmax(old_logits, -1)

    def logits_of(ps):
        return functional_call(net, ps, (obs,))

    def tree(flat: torch.Tensor) -> dict[str, torch.Tensor]:
        out, offset = {}, 0
        for n in names:
            k = params[n].numel()
            out[n] = flat[offset : offset + k].reshape(params[n].shape)
            offset += k
        return out

    _, pullback = vjp(logits_of, params)

    def gauss_newton(jv: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        u = (p_old * jv - p_old * (p_old * jv).sum(-1, keepdim=True)) / mask.sum()
        (g,) = pullback(u)
        return torch.cat([g[n].reshape(-1) for n in names]) + 0.1 * v

    def with_jvp(v):
        return gauss_newton(jvp(logits_of, (params,), (tree(v),))[1], v)

    t = time.perf_counter()
    _, linear = linearize(logits_of, params)
    trace_ms = (time.perf_counter() - t) * 1e3

    def with_linearize(v):
        return gauss_newton(linear(tree(v)), v)

    def kl_gradient_product():  # the product TRPO used before: double backward through the KL
        new = torch.distributions.Categorical(logits=net(obs))
        old = torch.distributions.Categorical(logits=old_logits)
        kl = torch.distributions.kl_divergence(old, new).mean()
        grads = torch.autograd.grad(kl, list(net.parameters()), create_graph=True)
        flat = torch.cat([g.reshape(-1) for g in grads])

        def product(v: torch.Tensor) -> torch.Tensor:
            hv = torch.autograd.grad(flat @ v, list(net.parameters()), retain_graph=True)
            return torch.cat([h.reshape(-1) for h in hv]) + 0.1 * v

        return product

    fvp = fisher_vector_product(net, obs, old_logits, mask, 0.1)
    double = kl_gradient_product()
    v = torch.randn(sum(p.numel() for p in params.values()))
    ref = fvp(v)
    for other in (with_jvp(v), with_linearize(v), double(v)):
        assert torch.allclose(ref, other, rtol=1e-4, atol=1e-6 * ref.abs().max())

    def forward_backward():
        loss = net(obs).logsumexp(-1).sum()
        torch.autograd.grad(loss, list(net.parameters()))

    print(f"\ntorch {torch.__version__}, {torch.get_num_threads()} threads, {size} observations\n")
    print("| what | ms |\n|---|---|")
    print(f"| forward + backward (for scale) | {ms(forward_backward):.1f} |")
    build = ms(lambda: fisher_vector_product(net, obs, old_logits, mask, 0.1))
    print(f"| models.trpo: the kept forward (vjp), once per update | {build:.1f} |")
    print(f"| models.trpo: product, jvp + vjp (used) | {ms(lambda: fvp(v)):.1f} |")
    print(f"| bench's own jvp + vjp (check) | {ms(lambda: with_jvp(v)):.1f} |")
    print(f"| build the KL gradient once per update (before) | {ms(kl_gradient_product):.1f} |")
    print(
        f"| product: one backward through the KL gradient (before) | {ms(lambda: double(v)):.1f} |"
    )
    print(f"| product: linearize + vjp | {ms(lambda: with_linearize(v)):.1f} |")
    print(f"| linearize's trace, once per update | {trace_ms:.0f} |")


if __name__ == "__main__":
    main()
