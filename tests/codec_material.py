"""The in-process encoder -> decoder pair of the codec tests: every frame through `Encoder.process`, its packets
through `Decoder.decode` in order, and the face region a viewer sees of a decoded frame."""
import numpy as np

from common.params import FaceParams
from common.projection import FaceShape
from common.quality import outline_mask
from decoder import Decoder, RenderedFrame
from encoder import Encoder
from encoder.tracker import InitialFit


def truth_start(truth) -> InitialFit:
    """The first frame of a synthetic truth track as the tracker's initial fit."""
    return InitialFit(FaceParams.from_names(truth.names, truth.params[0]), tuple(truth.shape_names),
                      np.asarray(truth.shape, float))


def outline(enc: Encoder, shown: RenderedFrame) -> np.ndarray:
    """The face region a viewer sees of a decoded frame: the filled outline of the model the decoder drew."""
    w, h = enc.info.image_size
    shape = FaceShape(au_names=enc.info.au_names, su_names=enc.info.shape_names, sigma=enc.info.shape)
    return outline_mask(shape.project(shown.frame.params, w, h), shape.model.used_vertices(), (h, w))


def run_pair(frames, encoder: Encoder, decoder: Decoder):
    """Every frame through encoder.process and its packets through decoder.decode, in order: (encoder reports
    by seq, rendered frames, decoder events, packets)."""
    reports, rendered, events, packets = {}, [], [], []
    for frame in frames:
        out = encoder.process(frame)
        packets += out.all_packets
        for report in out.frames:
            reports[report.seq] = report
        for packet in out.all_packets:
            for item in decoder.decode(packet.data, packet.kind):
                (rendered if isinstance(item, RenderedFrame) else events).append(item)
    for item in decoder.flush():
        (rendered if isinstance(item, RenderedFrame) else events).append(item)
    return reports, rendered, events, packets
