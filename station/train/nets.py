"""P-Net, R-Net and O-Net exactly as the released MTCNN Caffe prototxts (docs/mtcnn.md 1.1).

Module names follow facenet-pytorch so the original face weights load with ``load_state_dict``. Every
network returns ``(prob, bbox, landmarks)``: ``prob`` is the softmax over the two classes (channel 1 =
object), ``bbox`` the 4 box offsets and ``landmarks`` 10 values (x1..x5 then y1..y5, normalised to the
crop) or ``None`` when the landmark head is left out (the face weights have none for P-Net and R-Net).
Flattening before the first FC layer is the plain NCHW ``flatten(1)``: the face weights' transposed
order is fixed once when they are loaded (``station.train.face_weights``).
"""

from __future__ import annotations

import torch
from torch import nn

LANDMARK_VALUES = 10


class PNet(nn.Module):
    """12 x 12 proposal net, fully convolutional (stride 2, 12-pixel cell)."""

    input_size_px = 12

    def __init__(self, in_channels: int = 1, landmarks: bool = True) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.conv1 = nn.Conv2d(in_channels, 10, kernel_size=3)
        self.prelu1 = nn.PReLU(10)
        self.pool1 = nn.MaxPool2d(2, 2, ceil_mode=True)
        self.conv2 = nn.Conv2d(10, 16, kernel_size=3)
        self.prelu2 = nn.PReLU(16)
        self.conv3 = nn.Conv2d(16, 32, kernel_size=3)
        self.prelu3 = nn.PReLU(32)
        self.conv4_1 = nn.Conv2d(32, 2, kernel_size=1)
        self.conv4_2 = nn.Conv2d(32, 4, kernel_size=1)
        self.conv4_3 = nn.Conv2d(32, LANDMARK_VALUES, kernel_size=1) if landmarks else None

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        x = self.pool1(self.prelu1(self.conv1(x)))
        x = self.prelu2(self.conv2(x))
        x = self.prelu3(self.conv3(x))
        prob = torch.softmax(self.conv4_1(x), dim=1)
        lm = self.conv4_3(x) if self.conv4_3 is not None else None
        return prob, self.conv4_2(x), lm


class RNet(nn.Module):
    """24 x 24 refinement net."""

    input_size_px = 24

    def __init__(self, in_channels: int = 1, landmarks: bool = True) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.conv1 = nn.Conv2d(in_channels, 28, kernel_size=3)
        self.prelu1 = nn.PReLU(28)
        self.pool1 = nn.MaxPool2d(3, 2, ceil_mode=True)
        self.conv2 = nn.Conv2d(28, 48, kernel_size=3)
        self.prelu2 = nn.PReLU(48)
        self.pool2 = nn.MaxPool2d(3, 2, ceil_mode=True)
        self.conv3 = nn.Conv2d(48, 64, kernel_size=2)
        self.prelu3 = nn.PReLU(64)
        self.dense4 = nn.Linear(576, 128)
        self.prelu4 = nn.PReLU(128)
        self.dense5_1 = nn.Linear(128, 2)
        self.dense5_2 = nn.Linear(128, 4)
        self.dense5_3 = nn.Linear(128, LANDMARK_VALUES) if landmarks else None

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        x = self.pool1(self.prelu1(self.conv1(x)))
        x = self.pool2(self.prelu2(self.conv2(x)))
        x = self.prelu3(self.conv3(x))
        x = self.prelu4(self.dense4(x.flatten(1)))
        prob = torch.softmax(self.dense5_1(x), dim=1)
        lm = self.dense5_3(x) if self.dense5_3 is not None else None
        return prob, self.dense5_2(x), lm


class ONet(nn.Module):
    """48 x 48 output net; dropout 0.25 after the 256-wide FC as in the prototxt (inactive in eval)."""

    input_size_px = 48

    def __init__(self, in_channels: int = 1, landmarks: bool = True) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.conv1 = nn.Conv2d(in_channels, 32, kernel_size=3)
        self.prelu1 = nn.PReLU(32)
        self.pool1 = nn.MaxPool2d(3, 2, ceil_mode=True)
        self.conv2 = nn.Conv2d(32, 64, kernel_size=3)
        self.prelu2 = nn.PReLU(64)
        self.pool2 = nn.MaxPool2d(3, 2, ceil_mode=True)
        self.conv3 = nn.Conv2d(64, 64, kernel_size=3)
        self.prelu3 = nn.PReLU(64)
        self.pool3 = nn.MaxPool2d(2, 2, ceil_mode=True)
        self.conv4 = nn.Conv2d(64, 128, kernel_size=2)
        self.prelu4 = nn.PReLU(128)
        self.dense5 = nn.Linear(1152, 256)
        self.dropout5 = nn.Dropout(0.25)
        self.prelu5 = nn.PReLU(256)
        self.dense6_1 = nn.Linear(256, 2)
        self.dense6_2 = nn.Linear(256, 4)
        self.dense6_3 = nn.Linear(256, LANDMARK_VALUES) if landmarks else None

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        x = self.pool1(self.prelu1(self.conv1(x)))
        x = self.pool2(self.prelu2(self.conv2(x)))
        x = self.pool3(self.prelu3(self.conv3(x)))
        x = self.prelu4(self.conv4(x))
        x = self.prelu5(self.dropout5(self.dense5(x.flatten(1))))
        prob = torch.softmax(self.dense6_1(x), dim=1)
        lm = self.dense6_3(x) if self.dense6_3 is not None else None
        return prob, self.dense6_2(x), lm


class LNet(nn.Module):
    """Key-point stage after O-Net (ours, after MTCNNv2's det4 'LNet'): five 48 x 48 patches, one around
    each key point, in as five channels; out the ten point positions as fractions of their patches.

    det4 slices its 24 x 24 patches into five branches; here one O-Net-sized trunk reads them together, so a
    toe patch sees where its partner and the apex lie, at one trunk's cost. Landmark head only.
    """

    input_size_px = 48

    def __init__(self, in_channels: int = 5) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.conv1 = nn.Conv2d(in_channels, 32, kernel_size=3)
        self.prelu1 = nn.PReLU(32)
        self.pool1 = nn.MaxPool2d(3, 2, ceil_mode=True)
        self.conv2 = nn.Conv2d(32, 64, kernel_size=3)
        self.prelu2 = nn.PReLU(64)
        self.pool2 = nn.MaxPool2d(3, 2, ceil_mode=True)
        self.conv3 = nn.Conv2d(64, 64, kernel_size=3)
        self.prelu3 = nn.PReLU(64)
        self.pool3 = nn.MaxPool2d(2, 2, ceil_mode=True)
        self.conv4 = nn.Conv2d(64, 128, kernel_size=2)
        self.prelu4 = nn.PReLU(128)
        self.dense5 = nn.Linear(1152, 256)
        self.prelu5 = nn.PReLU(256)
        self.dense6 = nn.Linear(256, LANDMARK_VALUES)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.pool1(self.prelu1(self.conv1(x)))
        x = self.pool2(self.prelu2(self.conv2(x)))
        x = self.pool3(self.prelu3(self.conv3(x)))
        x = self.prelu4(self.conv4(x))
        return self.dense6(self.prelu5(self.dense5(x.flatten(1))))


STAGES: dict[str, type[nn.Module]] = {"pnet": PNet, "rnet": RNet, "onet": ONet}


def build(stage: str, in_channels: int = 1, landmarks: bool = True) -> nn.Module:
    """Network of one stage by name (``pnet``, ``rnet``, ``onet``)."""
    return STAGES[stage](in_channels=in_channels, landmarks=landmarks)


def parameter_count(net: nn.Module) -> int:
    return sum(int(p.numel()) for p in net.parameters())
