"""Make an exported segmentation net accept any input size (a multiple of 16).

The DSUNet is fully convolutional, but ``torch.onnx.export`` bakes the export size into the
graph: every decoder upsampling ``F.interpolate(x, size=skip.shape[-2:])`` becomes a Resize
whose ``sizes`` input is ``Concat(Shape(x)[0:2], constant [h, w])`` with the skip's height and
width AT THE EXPORT SIZE (e.g. [34, 60], [68, 120], [136, 240] for 480x272). Fed a 960x544
image the net would still upsample to 34x60 and fail at the next Concat.

:func:`make_size_dynamic` replaces each such ``sizes`` by the equivalent constant ``scales``
(output / input dims of the Resize at the export size: [1, 1, 2, 2] for the U-Net), drops the
Shape/Slice/Concat nodes that only fed it, and gives the image input and the mask output
symbolic height/width (the export size stays in the model's metadata as the default input
size). For an input whose sides are multiples of 2**levels (16) every skip is
exactly twice the upsampled map, so the ``scales`` Resize (nearest, asymmetric, floor) picks
the same source pixels as the ``sizes`` one: the outputs at the export size are bit-identical
(tests/test_unet_dynamic.py). `inspector train` exports dynamic nets through this function
(`inspector.train.models.export_onnx`); an older static file converts with

    python -m inspector.train.dynamic weights/unet.onnx OUT.onnx

Needs the ``onnx`` package (train/dev extras); the runtime needs only onnxruntime.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

# metadata_props of a converted net: its export size, the default input size of a caller that
# gives none (inspector.vision.unet, which reads them, defines the keys)
from inspector.vision.unet import EXPORT_HEIGHT_KEY, EXPORT_WIDTH_KEY


def _set_meta(model: Any, key: str, value: str) -> None:
    for p in model.metadata_props:
        if p.key == key:
            p.value = value
            return
    model.metadata_props.add(key=key, value=value)


def _static_shapes(model: Any) -> dict[str, list[int]]:
    """Tensor name -> static shape (every dim known) after ONNX shape inference."""
    from onnx import shape_inference

    inferred = shape_inference.infer_shapes(model, data_prop=True)  # data_prop: through Shape -> Concat
    g = inferred.graph
    out: dict[str, list[int]] = {}
    for vi in list(g.value_info) + list(g.input) + list(g.output):
        dims = vi.type.tensor_type.shape.dim
        if dims and all(d.HasField("dim_value") and d.dim_value > 0 for d in dims):
            out[vi.name] = [int(d.dim_value) for d in dims]
    return out


def _prune(graph: Any) -> None:
    """Drop nodes (and initializers) that no graph output depends on."""
    needed = {o.name for o in graph.output}
    keep = []
    for node in reversed(list(graph.node)):
        if any(o in needed for o in node.output):
            keep.append(node)
            needed.update(i for i in node.input if i)
    keep.reverse()
    del graph.node[:]
    graph.node.extend(keep)
    inits = [t for t in graph.initializer if t.name in needed]
    del graph.initializer[:]
    graph.initializer.extend(inits)


def make_size_dynamic(model: Any, height_name: str = "height", width_name: str = "width") -> Any:
    """A copy of an exported (static-size) segmentation ModelProto that runs at any input size.

    Parameters
    ----------
    model : onnx.ModelProto with one (1, 3, H, W) input and one (1, 1, H', W') output, exported
        at a static size; its Resize nodes with a ``sizes`` input must scale by whole factors
    height_name, width_name : symbolic names of the input's H and W (the output gets
        ``mask_<name>``)

    Returns
    -------
    onnx.ModelProto (checked with ``onnx.checker``); the input is not modified

    Raises
    ------
    ValueError
        when a Resize's sizes are not a whole multiple of its input at the export size (the
        graph then depends on the size in a way this rewrite cannot express).
    """
    import onnx
    from onnx import numpy_helper

    m = onnx.ModelProto()
    m.CopyFrom(model)
    shapes = _static_shapes(m)
    g = m.graph
    for k, node in enumerate(g.node):
        if node.op_type != "Resize" or len(node.input) < 4 or not node.input[3]:
            continue
        src, dst = shapes.get(node.input[0]), shapes.get(node.output[0])
        if src is None or dst is None or len(src) != len(dst):
            raise ValueError(f"Resize {node.name!r}: static shapes unknown (export at a fixed size first)")
        if any(b % a for a, b in zip(src, dst)):
            raise ValueError(f"Resize {node.name!r}: {src} -> {dst} is not a whole-factor upsampling")
        name = f"{node.name or f'resize_{k}'}_scales"
        scales = np.array([b // a for a, b in zip(src, dst)], np.float32)
        g.initializer.append(numpy_helper.from_array(scales, name))
        x, roi = node.input[0], node.input[1]
        del node.input[:]
        node.input.extend([x, roi, name])
    _prune(g)
    export_hw = shapes.get(g.input[0].name)
    if export_hw is None or len(export_hw) != 4:
        raise ValueError(f"{g.input[0].name}: the input has no static (N, C, H, W) shape")
    _set_meta(m, EXPORT_WIDTH_KEY, str(export_hw[3]))
    _set_meta(m, EXPORT_HEIGHT_KEY, str(export_hw[2]))
    for vi, (h, w) in ((g.input[0], (height_name, width_name)),
                       (g.output[0], (f"mask_{height_name}", f"mask_{width_name}"))):
        dims = vi.type.tensor_type.shape.dim
        if len(dims) != 4:
            raise ValueError(f"{vi.name}: expected a 4-D tensor, got {len(dims)} dims")
        for d, sym in ((dims[2], h), (dims[3], w)):
            d.Clear()
            d.dim_param = sym
    del g.value_info[:]  # the inferred static shapes are stale now
    onnx.checker.check_model(m)
    return m


def make_file_size_dynamic(src: str | Path, dst: str | Path) -> Path:
    """`make_size_dynamic` from file `src` to file `dst` (may be the same path); returns `dst`."""
    import onnx

    out = make_size_dynamic(onnx.load(str(src)))
    onnx.save(out, str(dst))
    return Path(dst)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("src", type=Path, help="exported ONNX net with a static input size")
    ap.add_argument("dst", type=Path, help="where to write the dynamic-size net (may equal src)")
    a = ap.parse_args()
    print(f"wrote {make_file_size_dynamic(a.src, a.dst)}")


if __name__ == "__main__":  # pragma: no cover
    main()
