"""The diffusion planner's networks traced for inference on CPU: the same operations, the
same bits, without the Python call overhead of ~45 module calls a decision.

Each trace is made once per module and shape per process and kept beside the module (each
keeps compiled graphs alive: tracing per episode grew a bench worker to 11 GB). A module
tracing cannot follow runs as it is, with a warning.
"""

from __future__ import annotations

import logging
import warnings
import weakref

import torch

from agent_node.policy.unet_gemm import GemmUnet

log = logging.getLogger(__name__)
_TRACED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # module -> {key: fast}


def traced_unet(unet, batch: int, kernels: str, cond_dim: int):
    """The U-Net traced and frozen for this batch size: at 5 candidates x 8 steps a
    denoising call is all call overhead, and tracing (with oneDNN off for convolutions
    this small) measured 2-2.5x faster here. With planning kernels "gemm", the GEMM
    re-layout of the same weights (agent_node/policy/unet_gemm.py), its body traced."""
    cache = _TRACED.setdefault(unet, {})
    key = (batch, kernels)
    if key not in cache:
        x = torch.zeros(batch, unet.horizon, unet.action_dim)
        k = torch.zeros(batch, dtype=torch.long)
        c = torch.zeros(batch, cond_dim)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                if kernels == "gemm":
                    gemm = GemmUnet(unet.eval()).eval()  # freezing needs eval mode
                    with torch.backends.mkldnn.flags(enabled=False):
                        body = torch.jit.freeze(torch.jit.trace(
                            gemm.body, (x, *gemm.film_terms(k[:1], c[:1]))))
                    gemm.body = body
                    cache[key] = gemm
                else:
                    cache[key] = torch.jit.freeze(torch.jit.trace(unet.eval(), (x, k, c)))
        except Exception as e:  # an exotic module tracing cannot follow: run it as it is
            log.warning("diffusion planner: tracing the U-Net failed (%s); running it "
                        "untraced, which is slower", e)
            cache[key] = GemmUnet(unet).eval() if kernels == "gemm" else unet
    return cache[key]


def attention_bias(allowed: torch.Tensor | None) -> torch.Tensor | None:
    """The bool attention mask as the additive float one attention applies (0 where a node
    may attend, -inf elsewhere): scaled_dot_product_attention converts a bool mask to this
    on every call, which was a quarter of an encoder pass. Every row allows its own node,
    so no row is all -inf."""
    if allowed is None:
        return None
    return torch.zeros(allowed.shape, dtype=torch.float32,
                       device=allowed.device).masked_fill_(~allowed, float("-inf"))


def traced_graph(graph, n_nodes: int, bias: torch.Tensor | None):
    """One frame's GraphEncoder traced for a roadmap of n_nodes, with `bias` (attention_bias
    of the mask) as its mask: measured 1.3x faster than the module with the bool mask, the
    same bits. Not frozen: freezing may merge linear layers that share an input, which need
    not keep the bits. Full attention (no mask) runs the module as it is."""
    if bias is None:
        return graph
    cache = _TRACED.setdefault(graph, {})
    key = n_nodes
    if key not in cache:
        d = graph.pos_embed.in_features
        args = (torch.zeros(1, n_nodes, graph.node_embed.in_features), torch.zeros(n_nodes, d),
                torch.zeros(1, graph.agent_embed.in_features), bias)
        try:
            with warnings.catch_warnings(), torch.no_grad():
                warnings.simplefilter("ignore")
                cache[key] = torch.jit.trace(graph.eval(), args, check_trace=False)
        except Exception as e:
            log.warning("diffusion planner: tracing the encoder failed (%s); running it "
                        "untraced, which is slower", e)
            cache[key] = graph
    return cache[key]
