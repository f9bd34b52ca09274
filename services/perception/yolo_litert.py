"""The shipped YOLO ``.tflite`` run by LiteRT at any input size (sides multiples of 32).

The Ultralytics export (NHWC, float input and output, int8 weights) has a
fixed 640x640 input, and a 1280x720 frame letterboxed into it is 44 %
padding. Its layers do not depend on the size except two nearest-neighbour
upsamplings with constant output sizes and the box decoding after the
three head maps (anchors for 8400 cells). :func:`sized_graph` rewrites the
graph for one input size: the input shape and the two upsampling sizes are
set, and the graph ends at the head maps ``(1, H/s, W/s, 64 + classes)``
for strides s = 8, 16, 32; :func:`decode_head` does what the cut-off part
did (YOLOv8's distribution-focal box decoding, class sigmoids), in input
pixels. The weights and the arithmetic up to the head are the file's own:
:class:`LiteRTYolo` checks the rewritten graph against the original at the
original size when it loads.

LiteRT, OpenCV and torch (ultralytics' letterbox and NMS) are imported when
a model is loaded, not with this module.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from laif.services.perception.detections import STRIDE_PX

if TYPE_CHECKING:
    from laif.services.perception.occluders import OccluderSettings

DFL_BINS = 16  # YOLOv8's box sides are distributions over 16 distances (in cells)
BOX_CHANNELS = 4 * DFL_BINS
CACHED_SIZES = 4  # a camera needs two graphs (full frame, crop); a folder of photos of several sizes a few more
# The rewritten graph reproduces the original up to float rounding (1e-4 px measured on the shipped file).
CHECK_BOX_PX, CHECK_SCORE = 0.05, 1e-4


class GraphNotResizable(ValueError):
    """The .tflite is not an Ultralytics YOLOv8-style detection export this module can resize."""


def _schema() -> Any:
    from ai_edge_litert import schema_py_generated

    return schema_py_generated


def _op_names(model: Any) -> list[str]:
    from ai_edge_litert.tools.flatbuffer_utils import get_builtin_code_from_operator_code

    names = {v: k for k, v in vars(_schema().BuiltinOperator).items() if not k.startswith("_")}
    return [
        names[get_builtin_code_from_operator_code(model.operatorCodes[op.opcodeIndex])]
        for op in model.subgraphs[0].operators
    ]


def sized_graph(model_bytes: bytes, input_hw: tuple[int, int], classes: int) -> bytes:
    """The graph of ``model_bytes`` for an input of ``input_hw`` pixels, ending at the three head maps.

    Parameters
    ----------
    model_bytes
        The .tflite file (an appended metadata zip is ignored).
    input_hw
        Input ``(height, width)`` in pixels, multiples of 32.
    classes
        Number of classes of the model (the head maps have ``64 + classes`` channels).

    Returns
    -------
    bytes
        A .tflite whose input is ``(1, height, width, 3)`` and whose outputs are the head maps,
        finest first: ``(1, height / s, width / s, 64 + classes)`` for s = 8, 16, 32.
    """
    from ai_edge_litert.tools import flatbuffer_utils

    height, width = input_hw
    if height % STRIDE_PX or width % STRIDE_PX:
        raise ValueError(f"input size {input_hw} is not a multiple of {STRIDE_PX}")
    model = flatbuffer_utils.convert_bytearray_to_object(model_bytes)
    if len(model.subgraphs) != 1:
        raise GraphNotResizable(f"{len(model.subgraphs)} subgraphs, expected one")
    graph, names = model.subgraphs[0], _op_names(model)
    source = graph.tensors[graph.inputs[0]]
    if len(graph.inputs) != 1 or list(source.shape[[0, 3]]) != [1, 3]:
        raise GraphNotResizable(f"input {source.shape.tolist()}, expected one (1, H, W, 3) image")
    heads = [
        int(op.outputs[0])
        for op, name in zip(graph.operators, names, strict=True)
        if name == "CONCATENATION"
        and len(graph.tensors[op.outputs[0]].shape) == 4
        and graph.tensors[op.outputs[0]].shape[3] == BOX_CHANNELS + classes
    ]
    if len(heads) != 3:
        raise GraphNotResizable(f"{len(heads)} head maps of {BOX_CHANNELS + classes} channels, expected 3")
    heads.sort(key=lambda t: -int(graph.tensors[t].shape[1]))
    producer = {int(t): k for k, op in enumerate(graph.operators) for t in op.outputs}
    needed: set[int] = set()
    pending = list(heads)
    while pending:
        k = producer.get(pending.pop())
        if k is not None and k not in needed:
            needed.add(k)
            pending.extend(int(t) for t in graph.operators[k].inputs if t >= 0)
    original_height = int(source.shape[1])
    for k in needed:
        if names[k] == "RESIZE_NEAREST_NEIGHBOR":
            size = graph.tensors[graph.operators[k].inputs[1]]
            old = np.frombuffer(bytes(model.buffers[size.buffer].data), np.int32)
            stride = original_height // int(old[0])
            model.buffers[size.buffer].data = np.array([height // stride, width // stride], np.int32).view(np.uint8)
    graph.operators = [op for k, op in enumerate(graph.operators) if k in needed]
    graph.outputs = np.array(heads, dtype=np.int32)
    source.shape = np.array([1, height, width, 3], dtype=np.int32)
    source.shapeSignature = None
    return bytes(flatbuffer_utils.convert_object_to_bytearray(model))


def _sigmoid(logits: NDArray[np.float32]) -> NDArray[np.float32]:
    return 1.0 / (1.0 + np.exp(-logits))


def decode_head(
    maps: list[NDArray[np.float32]], input_hw: tuple[int, int], min_score: float | None = None
) -> NDArray[np.float32]:
    """What the original graph computes from the head maps: boxes and class scores per cell.

    Parameters
    ----------
    maps
        The head maps, ``(1, gh, gw, 64 + classes)`` each, any order of strides.
    input_hw
        The input ``(height, width)`` in pixels (the stride of a map is ``height / gh``).
    min_score
        Keep only the cells whose best class scores above it (None: every cell).

    Returns
    -------
    ndarray, shape (4 + classes, N)
        Per cell of every map (``N`` = the number of cells, 8400 at 640x640, or those kept): box centre
        x, y, width, height in input pixels, then the class probabilities; ultralytics' NMS input.
    """
    parts = []
    bins = np.arange(DFL_BINS, dtype=np.float32)
    for head in maps:
        _, rows, cols, channels = head.shape
        cells = head.reshape(rows * cols, channels)
        index = np.arange(rows * cols)
        if min_score is not None:
            # NMS drops these cells first (best score <= its threshold); not decoding them saves most of the work.
            index = np.flatnonzero(_sigmoid(cells[:, BOX_CHANNELS:].max(axis=1)) > min_score)
            cells = cells[index]
        logits = cells[:, :BOX_CHANNELS].reshape(-1, 4, DFL_BINS)
        weights = np.exp(logits - logits.max(axis=2, keepdims=True))
        distance = (weights @ bins) / weights.sum(axis=2)  # (N, 4): left, top, right, bottom, in cells
        row, col = np.divmod(index.astype(np.float32), cols)
        x0, y0 = col + 0.5 - distance[:, 0], row + 0.5 - distance[:, 1]
        x1, y1 = col + 0.5 + distance[:, 2], row + 0.5 + distance[:, 3]
        stride = input_hw[0] / rows
        boxes = np.stack([(x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0]) * stride
        scores = _sigmoid(cells[:, BOX_CHANNELS:].T)
        parts.append(np.concatenate([boxes, scores]).astype(np.float32))
    return np.concatenate(parts, axis=1)


class LiteRTYolo:
    """The detector on a .tflite at the input size each call asks for: letterbox, LiteRT, decoding, NMS.

    Raises :class:`GraphNotResizable` when the file is not such an export or
    its rewritten graph does not reproduce the original.
    """

    def __init__(
        self, model_bytes: bytes, classes: int, settings: OccluderSettings, class_ids: list[int], threads: int
    ) -> None:
        self._bytes, self._classes, self._threads = model_bytes, classes, threads
        self._settings, self._class_ids = settings, class_ids
        self._graphs: OrderedDict[tuple[int, int], Any] = OrderedDict()
        self._check_against_original()

    def _interpreter(self, model: bytes) -> Any:
        from ai_edge_litert.interpreter import Interpreter

        interpreter = Interpreter(model_content=model, num_threads=self._threads)
        interpreter.allocate_tensors()
        return interpreter

    def _graph(self, input_hw: tuple[int, int]) -> Any:
        if input_hw in self._graphs:
            self._graphs.move_to_end(input_hw)
        else:
            self._graphs[input_hw] = self._interpreter(sized_graph(self._bytes, input_hw, self._classes))
            if len(self._graphs) > CACHED_SIZES:
                self._graphs.popitem(last=False)
        return self._graphs[input_hw]

    def raw(self, images: NDArray[np.float32], min_score: float | None = None) -> NDArray[np.float32]:
        """Boxes and class scores per cell, ``(4 + classes, N)``, of ``(1, H, W, 3)`` RGB images in [0, 1].

        ``min_score`` as in :func:`decode_head`.
        """
        input_hw = (int(images.shape[1]), int(images.shape[2]))
        interpreter = self._graph(input_hw)
        interpreter.set_tensor(interpreter.get_input_details()[0]["index"], images)
        interpreter.invoke()
        maps = [interpreter.get_tensor(d["index"]) for d in interpreter.get_output_details()]
        return decode_head(maps, input_hw, min_score)

    def _check_against_original(self) -> None:
        original = self._interpreter(self._bytes)
        [source], [result] = original.get_input_details(), original.get_output_details()
        if source["dtype"] != np.float32 or result["dtype"] != np.float32 or len(result["shape"]) != 3:
            raise GraphNotResizable("not a float-I/O detection export")
        _, height, width, _ = (int(n) for n in source["shape"])
        images = np.random.default_rng(0).random((1, height, width, 3), dtype=np.float32)
        original.set_tensor(source["index"], images)
        original.invoke()
        expected = original.get_tensor(result["index"])[0] * np.array(
            [[width], [height], [width], [height]] + [[1.0]] * self._classes, np.float32
        )
        got = self.raw(images)
        if got.shape != expected.shape:
            raise GraphNotResizable(f"the rewritten graph gives {got.shape}, the original {expected.shape}")
        box_error = float(np.abs(got[:4] - expected[:4]).max())
        score_error = float(np.abs(got[4:] - expected[4:]).max())
        if box_error > CHECK_BOX_PX or score_error > CHECK_SCORE:
            raise GraphNotResizable(
                f"the rewritten graph differs from the original by {box_error:.3g} px, {score_error:.3g} in score"
            )

    def predict(
        self, bgr: NDArray[np.uint8], input_hw: tuple[int, int]
    ) -> tuple[NDArray[np.float32], NDArray[np.int64], NDArray[np.float32]]:
        """Detections in ``bgr`` (an ``(h, w, 3)`` image) letterboxed into ``input_hw``.

        Returns
        -------
        tuple
            Boxes ``(n, 4)`` ``x_min, y_min, x_max, y_max`` in ``bgr``'s pixels, class ids ``(n,)``,
            scores ``(n,)``; ultralytics' letterbox and NMS, as its ``predict`` does.
        """
        import torch
        from ultralytics.data.augment import LetterBox
        from ultralytics.utils.nms import non_max_suppression
        from ultralytics.utils.ops import scale_boxes

        s = self._settings
        letterboxed = LetterBox(input_hw, auto=False, stride=STRIDE_PX)(image=bgr)
        images = letterboxed[None, :, :, ::-1].astype(np.float32) / np.float32(255.0)  # BGR to RGB in [0, 1]
        raw = torch.from_numpy(self.raw(images, s.confidence)[None])
        [found] = non_max_suppression(raw, s.confidence, s.iou, self._class_ids, max_det=s.max_detections)
        boxes = scale_boxes(input_hw, found[:, :4], bgr.shape[:2])
        return boxes.numpy(), found[:, 5].numpy().astype(np.int64), found[:, 4].numpy()
