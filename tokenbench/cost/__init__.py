"""Cost accounting: MACs (fvcore + analytic, which must agree), peak memory and FPS, ours and the paper's.

Convention (docs/cost.md): multiply-accumulates of one prefill forward (fvcore: 1 fused multiply-add = 1;
2 x MAC shown beside), LLM without lm head, full S x S attention, S = visual tokens kept + text tokens;
step total = encoder + reducer `macs()` + projector + LLM + head.

    analytic.py    closed-form decoder cost (MACs, parameters, KV cache, transients)
    flops.py       fvcore counts with the SDPA handle; HF decoders counted without lm head
    tracing.py     making a step's calls traceable (tensor inputs traced, the rest held fixed)
    backbones.py   Llama-2-7B / TinyLlama-1.1B (+ vision towers) from published configs, weight-free
    projection.py  paper-scale LLM MACs (both ways) and analytic fp16 memory for a visual-token count
    memory.py      torch.profiler tensor peak (CPU), cuda.max_memory_allocated, weight bytes
    timing.py      warm-up + median timing, and paired (interleaved) timing with ratio spread
    pipeline.py    one end-to-end step of a model that follows the cost protocol: count, memory, FPS
    paper.py       SToRM Table I cost columns and our reproduction
    report.py      the rows and tables `tokenbench cost` prints; results.py: the resumable JSON file
    reference.py   a small composition of real parts for tests and benchmarks (not the driving MLLM)

Submodules are imported on use (the CLI stays fast); nothing here downloads weights.
"""
