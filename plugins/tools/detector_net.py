"""A small anchor-free YOLO-style detector in torch: network, task-aligned loss, ONNX export.

Training-only (torch is the ``train`` extra); the appliance runs the exported file through
the "onnx" detector plugin, which reads it as an Ultralytics YOLOv8 export.

* Network: conv-BN-SiLU stages down to strides 8, 16 and 32 with CSP blocks (YOLOv8's C2f
  idea, one bottleneck each), a top-down neck (nearest upsampling and concatenation) and one
  head per level that predicts, per anchor point (the centre of a grid cell), the distances
  to the box's left, top, right and bottom edges (``softplus(raw) * stride``) and one
  sigmoid score per class; no objectness.
* Loss: YOLOv8's task-aligned assignment (TOOD): for each ground-truth box the candidates
  are the anchor points inside it or within one stride of its centre (so objects smaller
  than a cell still get one), ranked by ``score ** 0.5 * IoU ** 6``; the top 10 are
  positives, an anchor claimed twice goes to the box it overlaps most. Class targets are the
  alignment normalised to the box's best IoU; BCE on every anchor and class (anchors on
  ignored boxes excepted), GIoU on the positives, both weighted by the targets.
* Export: the output is exactly Ultralytics' ``[1, 4 + nc, N]`` (cx, cy, w, h in input pixels,
  then the class scores after the sigmoid, no NMS), with the metadata Ultralytics writes
  (``names`` as a dict literal, ``stride``, ``imgsz``, ``task``, ``batch``).
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

STRIDES = (8, 16, 32)
INPUT_HW = (480, 640)
WIDTHS = (16, 32, 48, 64, 96)


def conv(ci: int, co: int, k: int = 3, s: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(ci, co, k, s, k // 2, bias=False),
                         nn.BatchNorm2d(co, eps=1e-3, momentum=0.03), nn.SiLU())


class Bottleneck(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        self.a, self.b = conv(c, c), conv(c, c)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.b(self.a(x))


class CSP(nn.Module):
    """Half the channels through a bottleneck, half straight, then mixed by a 1x1."""

    def __init__(self, c: int) -> None:
        super().__init__()
        h = c // 2
        self.a, self.b, self.m, self.out = conv(c, h, 1), conv(c, h, 1), Bottleneck(h), conv(
            2 * h, c, 1)

    def forward(self, x: Tensor) -> Tensor:
        return self.out(torch.cat([self.a(x), self.m(self.b(x))], 1))


class SPPF(nn.Module):
    """Spatial pyramid pooling (fast): three chained 5x5 max-pools widen the deepest level's
    view to the size of the largest hulls at almost no cost (YOLOv5/v8)."""

    def __init__(self, c: int) -> None:
        super().__init__()
        h = c // 2
        self.a, self.out = conv(c, h, 1), conv(4 * h, c, 1)
        self.pool = nn.MaxPool2d(5, 1, 2)

    def forward(self, x: Tensor) -> Tensor:
        y = [self.a(x)]
        for _ in range(3):
            y.append(self.pool(y[-1]))
        return self.out(torch.cat(y, 1))


class DetectorNet(nn.Module):
    """Raw outputs: per level ``(B, 4 + nc, H / s, W / s)``, box logits then class logits."""

    def __init__(self, nc: int, widths: Sequence[int] = WIDTHS) -> None:
        super().__init__()
        c1, c2, c3, c4, c5 = widths
        self.nc = nc
        self.stem = nn.Sequential(conv(3, c1, 3, 2), conv(c1, c2, 3, 2))
        self.d3 = nn.Sequential(conv(c2, c3, 3, 2), CSP(c3))
        self.d4 = nn.Sequential(conv(c3, c4, 3, 2), CSP(c4))
        self.d5 = nn.Sequential(conv(c4, c5, 3, 2), CSP(c5), SPPF(c5))
        self.l5, self.n4 = conv(c5, c4, 1), conv(2 * c4, c4)
        self.l4, self.n3 = conv(c4, c3, 1), conv(2 * c3, c3)
        finals = [nn.Conv2d(c, 4 + nc, 1) for c in (c3, c4, c5)]
        for last, s in zip(finals, STRIDES, strict=True):
            nn.init.normal_(last.weight, std=0.01)
            # boxes: softplus -> 2 strides each way; scores: the prior of about 5 objects per
            # 640x640 image spread over the classes (Ultralytics' bias_init)
            last.bias = nn.Parameter(torch.cat([
                torch.full((4,), math.log(math.e ** 2.0 - 1.0)),
                torch.full((nc,), math.log(5 / nc / (640 / s) ** 2))]))
        self.heads = nn.ModuleList(nn.Sequential(conv(c, c), last)
                                   for c, last in zip((c3, c4, c5), finals, strict=True))

    def forward(self, x: Tensor) -> list[Tensor]:
        x = self.stem(x)
        p3 = self.d3(x)
        p4 = self.d4(p3)
        p5 = self.d5(p4)
        n4 = self.n4(torch.cat([F.interpolate(self.l5(p5), scale_factor=2.0), p4], 1))
        n3 = self.n3(torch.cat([F.interpolate(self.l4(n4), scale_factor=2.0), p3], 1))
        return [h(f) for h, f in zip(self.heads, (n3, n4, p5), strict=True)]


def anchor_points(input_hw: tuple[int, int], strides: Sequence[int] = STRIDES,
                  device: torch.device | None = None) -> tuple[Tensor, Tensor]:
    """Cell centres ``(N, 2)`` in input pixels (x, y), level by level, and their strides."""
    pts, st = [], []
    for s in strides:
        h, w = input_hw[0] // s, input_hw[1] // s
        ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device),
                                indexing="ij")
        pts.append(torch.stack([xs, ys], -1).reshape(-1, 2).float() * s + s / 2)
        st.append(torch.full((h * w,), float(s), device=device))
    return torch.cat(pts), torch.cat(st)


def flatten(raw: list[Tensor]) -> Tensor:
    """Per-level outputs -> ``(B, N, 4 + nc)``."""
    return torch.cat([r.flatten(2) for r in raw], 2).transpose(1, 2)


def decode_boxes(ltrb_raw: Tensor, points: Tensor, strides: Tensor) -> Tensor:
    """``(B, N, 4)`` raw distances -> boxes x0, y0, x1, y1 in input pixels."""
    d = F.softplus(ltrb_raw) * strides[:, None]
    return torch.cat([points - d[..., :2], points + d[..., 2:]], -1)


def box_iou(a: Tensor, b: Tensor, giou: bool = False, eps: float = 1e-7) -> Tensor:
    """Element-wise IoU (or GIoU) of broadcastable xyxy boxes ``(..., 4)``."""
    lt = torch.maximum(a[..., :2], b[..., :2])
    rb = torch.minimum(a[..., 2:], b[..., 2:])
    inter = (rb - lt).clamp(min=0).prod(-1)
    area_a = (a[..., 2:] - a[..., :2]).clamp(min=0).prod(-1)
    area_b = (b[..., 2:] - b[..., :2]).clamp(min=0).prod(-1)
    union = area_a + area_b - inter + eps
    iou = inter / union
    if not giou:
        return iou
    hull = (torch.maximum(a[..., 2:], b[..., 2:]) - torch.minimum(a[..., :2], b[..., :2]))
    hull_area = hull.clamp(min=0).prod(-1) + eps
    return iou - (hull_area - union) / hull_area


def _near(points: Tensor, strides: Tensor, boxes: Tensor, radius: float = 1.0) -> Tensor:
    """``(B, M, N)``: anchor points inside each box or within ``radius`` strides of its centre."""
    c = (boxes[..., :2] + boxes[..., 2:]) / 2
    half = (boxes[..., 2:] - boxes[..., :2]) / 2
    reach = torch.maximum(half[:, :, None, :], radius * strides[None, None, :, None])
    return ((points[None, None] - c[:, :, None, :]).abs() < reach).all(-1)


@torch.no_grad()
def assign(scores: Tensor, boxes: Tensor, points: Tensor, strides: Tensor, gt_boxes: Tensor,
           gt_cls: Tensor, gt_valid: Tensor, topk: int = 10, alpha: float = 0.5,
           beta: float = 6.0) -> tuple[Tensor, Tensor, Tensor]:
    """Task-aligned assignment. ``scores (B, N, nc)`` sigmoid, ``boxes (B, N, 4)`` predicted,
    ``gt_* (B, M, ...)`` padded with ``gt_valid``. Returns foreground ``(B, N)``, the target
    box ``(B, N, 4)`` and the soft class targets ``(B, N, nc)``."""
    b, n, nc = scores.shape
    m = gt_boxes.shape[1]
    if m == 0:
        return (torch.zeros(b, n, dtype=torch.bool), torch.zeros(b, n, 4),
                torch.zeros(b, n, nc))
    cand = _near(points, strides, gt_boxes) & gt_valid[:, :, None]
    iou = box_iou(gt_boxes[:, :, None, :], boxes[:, None, :, :]).clamp(min=0)  # (B, M, N)
    cls_idx = gt_cls.clamp(min=0)[:, :, None].expand(b, m, n)
    s = torch.gather(scores.transpose(1, 2), 1, cls_idx)  # (B, M, N) score of the gt's class
    align = s.pow(alpha) * iou.pow(beta) * cand
    top = torch.topk(align, min(topk, n), dim=-1).indices
    pos = torch.zeros_like(cand).scatter_(-1, top, True) & cand
    # an anchor claimed by several boxes goes to the one it overlaps most
    multi = pos.sum(1, keepdim=True) > 1
    best = torch.zeros_like(pos).scatter_(1, iou.argmax(1, keepdim=True), True)
    pos = torch.where(multi, best & pos.any(1, keepdim=True), pos)
    fg = pos.any(1)
    gt_idx = pos.float().argmax(1)  # (B, N)
    tgt_boxes = torch.gather(gt_boxes, 1, gt_idx[..., None].expand(b, n, 4))
    tgt_cls = torch.gather(gt_cls.clamp(min=0), 1, gt_idx)
    align = align * pos
    norm = (align * (iou * pos).amax(-1, keepdim=True)
            / (align.amax(-1, keepdim=True) + 1e-9)).amax(1)  # (B, N)
    tgt_scores = F.one_hot(tgt_cls, nc).float() * (norm * fg)[..., None]
    return fg, tgt_boxes, tgt_scores


class DetectionLoss:
    """Task-aligned BCE + GIoU loss on the raw outputs of :class:`DetectorNet`."""

    def __init__(self, nc: int, input_hw: tuple[int, int], box_gain: float = 5.0,
                 cls_gain: float = 1.0) -> None:
        self.nc = nc
        self.points, self.strides = anchor_points(input_hw)
        self.box_gain, self.cls_gain = box_gain, cls_gain

    def __call__(self, raw: list[Tensor], gt_boxes: Tensor, gt_cls: Tensor, gt_valid: Tensor,
                 ignore_boxes: Tensor, ignore_valid: Tensor) -> tuple[Tensor, dict[str, float]]:
        p = flatten(raw)
        boxes = decode_boxes(p[..., :4], self.points, self.strides)
        logits = p[..., 4:]
        fg, tgt_boxes, tgt_scores = assign(logits.detach().sigmoid(), boxes.detach(),
                                           self.points, self.strides, gt_boxes, gt_cls,
                                           gt_valid)
        weight = torch.ones_like(fg, dtype=torch.float32)
        if ignore_boxes.shape[1]:
            near = (_near(self.points, self.strides, ignore_boxes)
                    & ignore_valid[:, :, None]).any(1)
            weight = torch.where(near & ~fg, 0.0, weight)
        total = tgt_scores.sum().clamp(min=1.0)
        bce = F.binary_cross_entropy_with_logits(logits, tgt_scores, reduction="none")
        l_cls = (bce.sum(-1) * weight).sum() / total
        if fg.any():
            w = tgt_scores.sum(-1)[fg]
            l_box = ((1.0 - box_iou(boxes[fg], tgt_boxes[fg], giou=True)) * w).sum() / total
        else:
            l_box = boxes.sum() * 0.0
        loss = self.box_gain * l_box + self.cls_gain * l_cls
        return loss, {"box": float(l_box.detach()), "cls": float(l_cls.detach()),
                      "fg": float(fg.sum())}


class YoloV8Export(nn.Module):
    """The trained net with Ultralytics' output: ``(1, 4 + nc, N)`` cx, cy, w, h, scores."""

    points: Tensor
    strides: Tensor

    def __init__(self, net: DetectorNet, input_hw: tuple[int, int]) -> None:
        super().__init__()
        self.net = net
        points, strides = anchor_points(input_hw)
        self.register_buffer("points", points)
        self.register_buffer("strides", strides)

    def forward(self, x: Tensor) -> Tensor:
        p = flatten(self.net(x))
        b = decode_boxes(p[..., :4], self.points, self.strides)
        xywh = torch.cat([(b[..., :2] + b[..., 2:]) / 2, b[..., 2:] - b[..., :2]], -1)
        return torch.cat([xywh, p[..., 4:].sigmoid()], -1).transpose(1, 2)


def ultralytics_metadata(names: Sequence[str], input_hw: tuple[int, int]) -> dict[str, str]:
    """The metadata props an Ultralytics detect export carries, in its formats."""
    return {"description": "edge camera detector (trained on simulated renders)",
            "author": "edge-perception", "task": "detect", "batch": "1",
            "stride": str(max(STRIDES)), "imgsz": str(list(input_hw)),
            "names": str(dict(enumerate(names)))}


def export_onnx(net: DetectorNet, path: str | Path, names: Sequence[str],
                input_hw: tuple[int, int] = INPUT_HW,
                training: dict[str, Any] | None = None) -> Path:
    """Write the net as ONNX (opset 17, input ``images`` ``[1, 3, h, w]``, output
    ``output0``) with Ultralytics metadata plus ``edge_training`` (a JSON summary)."""
    import onnx

    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(out.suffix + ".tmp")
    model = YoloV8Export(net.eval(), input_hw).eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model, (torch.zeros(1, 3, *input_hw),), str(tmp), dynamo=False,
                          opset_version=17, input_names=["images"], output_names=["output0"],
                          do_constant_folding=True)
    proto = onnx.load(str(tmp))
    meta = ultralytics_metadata(names, input_hw)
    if training is not None:
        meta["edge_training"] = json.dumps(training)
    del proto.metadata_props[:]
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    proto.doc_string = meta["description"]
    onnx.checker.check_model(proto)
    onnx.save(proto, str(tmp))
    tmp.replace(out)
    return out


class ModelEma:
    """Exponential moving average of the weights (and BN buffers), ramped in at the start."""

    def __init__(self, net: nn.Module, decay: float = 0.998, tau: float = 200.0) -> None:
        import copy

        self.ema = copy.deepcopy(net).eval()
        for p in self.ema.parameters():
            p.requires_grad_(False)
        self.decay, self.tau, self.updates = decay, tau, 0

    @torch.no_grad()
    def update(self, net: nn.Module) -> None:
        self.updates += 1
        d = self.decay * (1.0 - math.exp(-self.updates / self.tau))
        src = net.state_dict()
        for k, v in self.ema.state_dict().items():
            if v.dtype.is_floating_point:
                v.mul_(d).add_(src[k].detach(), alpha=1.0 - d)
            else:
                v.copy_(src[k])


def load_onnx_weights(net: DetectorNet, path: str | Path, grey_channel: int | None = None
                      ) -> None:
    """Start ``net`` from an exported model (:func:`export_onnx`): its convolutions in the
    order they run, matched by shape; the exporter folded each batch norm into its
    convolution, so each norm is left as the identity with the folded bias (the network
    computes exactly what the file does: checked against onnxruntime) until
    :func:`calibrate_norms` gives it statistics to train from. ``grey_channel``: the input
    channel that carries the grey image the file's RGB input saw in colour; the first
    layer's RGB weights are summed onto it and the other two start at zero (a warm start
    for a new input, such as the early composite's B = visual grey)."""
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(path))
    init = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    nodes = [n for n in model.graph.node if n.op_type == "Conv"]
    order: list[nn.Conv2d] = []
    hooks = [m.register_forward_hook(lambda mod, _i, _o: order.append(mod))
             for m in net.modules() if isinstance(m, nn.Conv2d)]
    try:
        with torch.no_grad():
            net.eval()(torch.zeros(1, 3, *INPUT_HW))
    finally:
        for h in hooks:
            h.remove()
    shapes = [tuple(init[n.input[1]].shape) for n in nodes]
    if len(order) != len(nodes) or any(tuple(c.weight.shape) != s
                                       for c, s in zip(order, shapes, strict=False)):
        raise ValueError(f"{path}: its convolutions do not match this network's")
    norms = {id(seq[0]): seq[1] for seq in net.modules()
             if isinstance(seq, nn.Sequential) and len(seq) >= 2
             and isinstance(seq[0], nn.Conv2d) and isinstance(seq[1], nn.BatchNorm2d)}
    with torch.no_grad():
        for conv_mod, node in zip(order, nodes, strict=True):
            w = torch.from_numpy(init[node.input[1]].copy())
            b = torch.from_numpy(init[node.input[2]].copy()) if len(node.input) > 2 else \
                torch.zeros(w.shape[0])
            conv_mod.weight.copy_(w)
            bn = norms.get(id(conv_mod))
            if bn is None:
                assert conv_mod.bias is not None
                conv_mod.bias.copy_(b)
                continue
            bn.running_mean.zero_()
            bn.running_var.fill_(1.0 - bn.eps)
            bn.weight.fill_(1.0)
            bn.bias.copy_(b)
        _check_against(net, path, model)
        if grey_channel is not None:
            first = order[0].weight
            summed = first.sum(dim=1)
            first.zero_()
            first[:, grey_channel] = summed


def _check_against(net: DetectorNet, path: str | Path, model: Any) -> None:
    """The loaded net's exported form against onnxruntime on a random image."""
    import onnxruntime as ort

    x = torch.rand(1, 3, *INPUT_HW)
    ours = YoloV8Export(net.eval(), INPUT_HW)(x).numpy()
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    theirs = sess.run(None, {sess.get_inputs()[0].name: x.numpy()})[0]
    err = float(abs(ours - theirs).max())
    if err > 1e-3 * max(1.0, float(abs(theirs).max())):
        raise ValueError(f"{path}: loaded weights differ from the file's outputs by {err:g}")


def calibrate_norms(net: DetectorNet, images: Tensor) -> None:
    """Give each identity batch norm (after :func:`load_onnx_weights`) the statistics of its
    convolution's outputs on ``images``, with the scale and shift that keep the network's
    function: (y - mu) / sigma * sigma + mu + b. Training then normalises from there."""
    stats: dict[int, tuple[Tensor, Tensor]] = {}
    pairs = [(seq[0], seq[1]) for seq in net.modules()
             if isinstance(seq, nn.Sequential) and len(seq) >= 2
             and isinstance(seq[0], nn.Conv2d) and isinstance(seq[1], nn.BatchNorm2d)]

    def record(mod: nn.Module, _i: Any, out: Tensor) -> None:
        stats[id(mod)] = (out.mean(dim=(0, 2, 3)), out.var(dim=(0, 2, 3), unbiased=False))

    hooks = [c.register_forward_hook(record) for c, _ in pairs]
    try:
        with torch.no_grad():
            net.eval()(images)
    finally:
        for h in hooks:
            h.remove()
    with torch.no_grad():
        for c, bn in pairs:
            mu, var = stats[id(c)]
            var = var.clamp_min(1e-6)
            bn.running_mean.copy_(mu)
            bn.running_var.copy_(var)
            bn.bias.add_(mu)
            bn.weight.copy_(torch.sqrt(var + bn.eps))
