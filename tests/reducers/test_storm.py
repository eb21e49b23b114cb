"""SToRM and its variants: the paper's equations as oracles, plus the generic reducer contract."""

import math

import pytest
import torch
import torch.nn.functional as F

import reducers
from reducers import Context, frame_budgets
from reducers.storm_acm import assignment_weights
from reducers.storm_predictor import ImportancePredictor, PredictorConfig, window_frame_indices

STORM_IDS = ["storm", "storm-anchors", "storm-soft", "storm-nowindow", "storm-transformer",
             "storm-transformer-nowindow"]


def make(rid, T=3, N=9, D=16, budget=7, **kw):
    torch.manual_seed(0)
    return reducers.create(rid, budget=budget, dim=D, frames=T, tokens_per_frame=N, **kw)


def train_ctx(T, N, B=2, seed=0, labels=None):
    g = torch.Generator().manual_seed(seed)
    labels = torch.rand(B, T * N, generator=torch.Generator().manual_seed(99)) if labels is None else labels
    return Context(T=T, N=N, training=True, generator=g, pseudo_labels=labels)


# ------------------------------------------------------------------------------------------ generic contract
@pytest.mark.parametrize("rid", STORM_IDS)
def test_generic_contract(rid):
    assert rid in reducers.available()
    for T, N, D, budget in [(1, 4, 8, 3), (3, 9, 16, 7), (4, 16, 8, 64), (2, 25, 32, 5)]:
        r = make(rid, T, N, D, budget)
        assert r.learned
        x = torch.randn(3, T * N, D)
        out = r.reduce(x, Context(T=T, N=N))
        assert out.shape == (3, budget, D) and torch.isfinite(out).all()
        one = r.reduce(x[1:2], Context(T=T, N=N))
        torch.testing.assert_close(one, out[1:2], rtol=1e-5, atol=1e-5)  # batch independence
        bf = r.to(torch.bfloat16).reduce(x.bfloat16(), Context(T=T, N=N))
        assert bf.shape == (3, budget, D) and bf.dtype == torch.bfloat16 and torch.isfinite(bf).all()
    # training: determinism for one generator seed, a gradient for every parameter
    r = make(rid)
    x = torch.randn(2, 27, 16)
    outs = []
    for _ in range(2):
        r.zero_grad()
        ctx = train_ctx(3, 9)
        out = r.reduce(x, ctx)
        (out.sum() + sum(ctx.aux_losses.values())).backward()
        outs.append(out.detach())
        for name, p in r.named_parameters():
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert torch.equal(outs[0], outs[1])


@pytest.mark.parametrize("rid", ["storm", "storm-transformer-nowindow"])
def test_bad_input_and_geometry_mismatch_raise(rid):
    r = make(rid, T=3, N=9, D=16)
    with pytest.raises(ValueError, match="built for"):
        r.reduce(torch.randn(1, 4 * 9, 16), Context(T=4, N=9))  # other T
    with pytest.raises(ValueError, match="built for"):
        r.reduce(torch.randn(1, 3 * 16, 16), Context(T=3, N=16))  # other N
    with pytest.raises(ValueError, match="D=16"):
        r.reduce(torch.randn(1, 27, 8), Context(T=3, N=9))  # other D
    with pytest.raises(ValueError, match="NaN"):
        r.reduce(torch.full((1, 27, 16), float("nan")), Context(T=3, N=9))
    with pytest.raises(ValueError, match="pseudo_labels"):
        r.reduce(torch.randn(1, 27, 16), Context(T=3, N=9, training=True, generator=torch.Generator()))
    with pytest.raises(ValueError, match="pseudo_labels must be"):
        r.reduce(torch.randn(1, 27, 16), train_ctx(3, 9, B=1, labels=torch.rand(1, 20)))
    with pytest.raises(ValueError, match="must be a torch.Generator, got int"):
        r.reduce(torch.randn(1, 27, 16), Context(T=3, N=9, training=True, generator=3,
                                                 pseudo_labels=torch.rand(1, 27)))


@pytest.mark.parametrize("rid", STORM_IDS)
def test_non_finite_predicted_scores_raise_instead_of_keeping_each_frames_first_tokens(rid):
    r = make(rid, T=3, N=9, D=16)
    with torch.no_grad():
        next(r.predictor.parameters()).view(-1)[0] = float("nan")
    with pytest.raises(ValueError, match="scores contain NaN"):
        r.reduce(torch.randn(1, 27, 16), Context(T=3, N=9))


# ------------------------------------------------------------------------------------------ eq. 2
def eq2_window(T, tau, radius, dilation):
    """Eq. 2 literally, 1-based frames with replication padding."""
    return [min(max(k, 1), T) for k in range(tau - radius * dilation, tau + radius * dilation + 1, dilation)]


def test_window_indices_match_eq2_with_replication_padding():
    assert window_frame_indices(5).tolist() == [[0, 0, 2], [0, 1, 3], [0, 2, 4], [1, 3, 4], [2, 4, 4]]
    for T in (1, 2, 5, 30):
        for radius, dilation in [(1, 1), (1, 2), (2, 1), (2, 3)]:
            idx = window_frame_indices(T, radius, dilation)
            assert idx.shape == (T, 2 * radius + 1)
            for tau in range(1, T + 1):
                assert (idx[tau - 1] + 1).tolist() == eq2_window(T, tau, radius, dilation)
    with pytest.raises(ValueError, match="dilation"):
        window_frame_indices(5, radius=1, dilation=3)  # kappa must be in [1, l+1]


@pytest.mark.parametrize("kind", ["mixer", "transformer"])
def test_windowed_predictor_sees_only_its_window(kind):
    # One block: the scores of frame tau depend only on the frames of W(tau) = (tau-2, tau, tau+2).
    torch.manual_seed(0)
    T, N, D = 5, 4, 8
    win = ImportancePredictor(PredictorConfig(T, N, D, kind=kind, window=True, depth=1))
    full = ImportancePredictor(PredictorConfig(T, N, D, kind=kind, window=False, depth=1))
    x = torch.randn(1, T * N, D)
    y = x.clone()
    y[:, 4 * N:] += torch.randn(N, D)  # change frame index 4 only; W(0) = {0, 2}, W(1) = {0, 1, 3} exclude it
    s_x, s_y = win(x).reshape(T, N), win(y).reshape(T, N)
    torch.testing.assert_close(s_x[:2], s_y[:2], rtol=0, atol=0)
    assert not torch.allclose(s_x[2], s_y[2])  # W(2) = {0, 2, 4} includes it
    assert not torch.allclose(full(x).reshape(T, N)[0], full(y).reshape(T, N)[0])  # no window: all frames


# ------------------------------------------------------------------------------------------ eq. 10, STE
def test_hard_assignment_is_one_hot_forward_and_softmax_gradient_backward():
    torch.manual_seed(0)
    logits = torch.randn(2, 3, 4, 6, requires_grad=True)  # [B, T, K anchors, C context]
    rows, cols = torch.ones(3, 4, dtype=torch.bool), torch.ones(3, 6, dtype=torch.bool)
    tau = 0.7
    w = assignment_weights(logits, rows, cols, "hard", temperature=tau)
    expected = F.one_hot(logits.argmax(dim=-2), 4).movedim(-1, -2).float()
    assert torch.equal(w, expected)  # exactly one-hot, one anchor per context column
    g = torch.randn_like(w)
    (w * g).sum().backward()
    ste_grad = logits.grad.clone()
    logits.grad = None
    (torch.softmax(logits / tau, dim=-2) * g).sum().backward()
    torch.testing.assert_close(ste_grad, logits.grad)
    soft = assignment_weights(logits, rows, cols, "soft", temperature=tau)
    torch.testing.assert_close(soft, torch.softmax(logits / tau, dim=-2))
    # padding anchors never win; padding columns contribute nothing
    rows[0, 0] = False
    cols[1, 2] = False
    w = assignment_weights(logits, rows, cols, "hard")
    assert w[:, 0, 0].abs().sum() == 0 and w[:, 1, :, 2].abs().sum() == 0


# ------------------------------------------------------------------------------------------ selection
def test_storm_anchors_returns_top_k_tokens_by_predicted_score():
    T, N, D, budget = 3, 9, 16, 7
    r = make("storm-anchors", T, N, D, budget)
    x = torch.randn(2, T * N, D)
    ctx = Context(T=T, N=N)
    out = r.reduce(x, ctx)
    z = F.layer_norm(x, (D,), r.input_norm.weight, r.input_norm.bias)  # eq. 1: anchors are rows of Z~
    budgets = frame_budgets(budget, T)
    assert budgets == [2, 2, 3]
    for b in range(2):
        rows = []
        for t, k in enumerate(budgets):
            top = ctx.scores[b, t * N:(t + 1) * N].topk(k).indices.sort().values + t * N
            rows.append(top)
        expected_index = torch.cat(rows)
        assert torch.equal(ctx.source_index[b], expected_index)
        torch.testing.assert_close(out[b], z[b, expected_index])


def test_per_frame_budgets_with_remainder_and_frame_major_order():
    T, N, budget = 4, 9, 10  # 10 // 4 = 2 per frame, remainder 2 to the two most recent frames
    for rid in ["storm", "storm-soft"]:
        r = make(rid, T, N, 16, budget)
        ctx = Context(T=T, N=N)
        r.reduce(torch.randn(2, T * N, 16), ctx)
        frames = ctx.source_index // N
        assert torch.bincount(frames[0], minlength=T).tolist() == frame_budgets(budget, T) == [2, 2, 3, 3]
        assert (frames.diff(dim=1) >= 0).all()  # frame-major
        # every input token goes to exactly one output (hard) or is split over its frame's anchors (soft)
        torch.testing.assert_close(ctx.source_map.sum(1), torch.ones(2, T * N))
        if rid == "storm":
            assert set(ctx.source_map.unique().tolist()) <= {0.0, 1.0}
    # budget < T: the oldest frames get no token, and every output still comes from a valid frame
    r = make("storm", 5, 4, 8, 3)
    ctx = Context(T=5, N=4)
    out = r.reduce(torch.randn(1, 20, 8), ctx)
    assert out.shape == (1, 3, 8) and torch.isfinite(out).all()
    assert (ctx.source_index // 4).tolist() == [[2, 3, 4]]


def test_hard_merge_matches_eqs_9_to_11_for_one_frame():
    T, N, D, budget = 2, 9, 16, 6
    r = make("storm", T, N, D, budget).eval()
    x = torch.randn(1, T * N, D)
    ctx = Context(T=T, N=N)
    out = r.reduce(x, ctx)
    acm = r.acm
    z = F.layer_norm(x, (D,), r.input_norm.weight, r.input_norm.bias)[0]
    for t in range(T):
        frame = z[t * N:(t + 1) * N]
        s = ctx.scores[0, t * N:(t + 1) * N]
        anchors_idx = s.topk(3).indices.sort().values
        context_idx = torch.tensor([i for i in range(N) if i not in anchors_idx.tolist()])
        a, c = frame[anchors_idx], frame[context_idx]
        ln = lambda v: F.layer_norm(v, (D,), acm.norm.weight, acm.norm.bias)  # noqa: E731
        q, k, v = ln(a) @ acm.w_q.weight.T, ln(c) @ acm.w_k.weight.T, ln(c) @ acm.w_v.weight.T
        m = torch.softmax(q @ k.T / math.sqrt(acm.head_dim), dim=0)  # over anchors, per context column
        m_hat = F.one_hot(m.argmax(0), 3).T.float()
        expected = a + (m_hat @ v) @ acm.w_o.weight.T  # eq. 11: a sum, not a mean
        torch.testing.assert_close(out[0, 3 * t:3 * t + 3], expected, rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------------------ training
def test_eval_is_deterministic_and_training_noise_follows_the_generator():
    r = make("storm")
    x = torch.randn(2, 27, 16)
    e1 = r.reduce(x, Context(T=3, N=9, generator=torch.Generator().manual_seed(1)))
    e2 = r.reduce(x, Context(T=3, N=9, generator=torch.Generator().manual_seed(2)))
    assert torch.equal(e1, e2)
    t1 = r.reduce(x, train_ctx(3, 9, seed=1))
    t1b = r.reduce(x, train_ctx(3, 9, seed=1))
    t2 = r.reduce(x, train_ctx(3, 9, seed=2))
    assert torch.equal(t1, t1b)
    assert not torch.allclose(t1, t2)  # Gumbel noise changed some hard assignments


def test_score_loss_is_lambda_times_l1():
    x = torch.randn(2, 27, 16)
    labels = torch.rand(2, 27) * 1e-2
    for weight in (50.0, 3.0):
        r = make("storm", score_weight=weight)
        ctx = train_ctx(3, 9, labels=labels)
        r.reduce(x, ctx)
        assert set(ctx.aux_losses) == {"score"}
        expected = weight * (ctx.scores.detach() - labels).abs().mean()
        torch.testing.assert_close(ctx.aux_losses["score"].detach(), expected)
    ctx = Context(T=3, N=9)
    make("storm").reduce(x, ctx)
    assert ctx.aux_losses == {} and ctx.scores.shape == (2, 27)  # no loss at inference


@pytest.mark.parametrize("rid", ["storm", "storm-anchors", "storm-transformer"])
def test_predictor_learns_only_from_the_score_loss(rid):
    r = make(rid)
    x = torch.randn(2, 27, 16)
    ctx = train_ctx(3, 9)
    out = r.reduce(x, ctx)
    out.sum().backward(retain_graph=True)
    for name, p in r.predictor.named_parameters():
        assert p.grad is None or p.grad.abs().sum() == 0, name  # top-K blocks the output path
    if r.acm is not None:
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in r.acm.parameters())
    assert r.input_norm.weight.grad.abs().sum() > 0  # eq. 1's LayerNorm feeds the output too
    r.zero_grad()
    ctx.aux_losses["score"].backward()
    for name, p in r.predictor.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert r.input_norm.weight.grad.abs().sum() > 0  # ... and the predictor
    if r.acm is not None:
        assert all(p.grad is None or p.grad.abs().sum() == 0 for p in r.acm.parameters())


# ------------------------------------------------------------------------------------------ score_scale
@pytest.mark.parametrize("rid", ["storm", "storm-anchors"])
def test_score_scale_scales_the_scores_and_keeps_the_selection(rid):
    x = torch.randn(2, 27, 16)
    plain, scaled = make(rid, score_scale=1.0), make(rid, score_scale=1 / 27)
    assert torch.equal(torch.cat([p.flatten() for p in plain.parameters()]),
                       torch.cat([p.flatten() for p in scaled.parameters()]))  # the same weights
    ctx_p, ctx_s = Context(T=3, N=9), Context(T=3, N=9)
    out_p, out_s = plain.reduce(x, ctx_p), scaled.reduce(x, ctx_s)
    torch.testing.assert_close(ctx_s.scores, ctx_p.scores / 27)
    assert torch.equal(ctx_s.source_index, ctx_p.source_index)
    torch.testing.assert_close(out_s, out_p)
    ctx = train_ctx(3, 9, labels=torch.rand(2, 27) * 1e-2)
    scaled.reduce(x, ctx)  # the score loss compares the scaled scores with the labels
    torch.testing.assert_close(ctx.aux_losses["score"].detach(),
                               50.0 * (ctx.scores.detach() - ctx.pseudo_labels).abs().mean())
    for bad in (0.0, -1.0):
        with pytest.raises(ValueError, match="score_scale"):
            make(rid, score_scale=bad)


@pytest.mark.parametrize("rid", ["storm", "storm-anchors", "storm-transformer-nowindow"])
def test_the_default_score_scale_is_the_uniform_label_and_is_in_the_training_key(rid):
    default, literal = make(rid), make(rid, score_scale=1.0)  # make's geometry: T=3, N=9
    assert default.score_scale == pytest.approx(1 / 27)
    assert default.training_key() == {"score_scale": default.score_scale}
    assert literal.training_key() == {}  # eq. 8 literally: the hashes of checkpoints from before it
    assert make(rid, score_scale=0.5).training_key() == {"score_scale": 0.5}


def fit_scores(score_scale: float, steps: int = 40) -> tuple[float, float]:
    """AdamW at stage 3's lr on the score loss alone, sum-1 labels (a fixed map plus noise) over T*N =
    600 tokens: (l1 of the fitted scores, l1 of the constant 1/(T*N))."""
    T, N, D = 6, 100, 16
    g = torch.Generator().manual_seed(5)
    fixed = torch.rand(1, T * N, generator=g)
    x = torch.randn(8, T * N, D, generator=g)
    labels = fixed + 0.3 * torch.rand(8, T * N, generator=g)
    labels = labels / labels.sum(1, keepdim=True)
    r = make("storm-anchors", T=T, N=N, D=D, budget=120, depth=1, score_scale=score_scale)
    opt = torch.optim.AdamW(r.parameters(), lr=1e-3, weight_decay=0.01)
    for _ in range(steps):
        ctx = train_ctx(T, N, B=8, labels=labels)
        r.reduce(x, ctx)
        opt.zero_grad()
        ctx.aux_losses["score"].backward()
        opt.step()
    with torch.no_grad():
        ctx = Context(T=T, N=N)
        r.reduce(x, ctx)
    return float((ctx.scores - labels).abs().mean()), float((labels - 1 / (T * N)).abs().mean())


def test_score_scale_of_the_uniform_label_lets_adamw_fit_sum1_labels():
    # why the option exists (reducers/storm.py): with s = W5 U the scores stay far from labels of
    # about 1/(T*N), worse than a constant; in units of the uniform label the same steps fit them
    plain, constant = fit_scores(1.0)
    scaled, _ = fit_scores(1 / 600)
    assert plain > constant
    assert scaled < constant < plain
