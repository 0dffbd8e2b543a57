import numpy as np
import pytest

from hi2gsloc_ros.formats.image_codec import SUPPORTED_ENCODINGS, ImageDecodeError, decode_image, encode_image_rgb8


def _rgb(h=4, w=5, seed=0):
    return np.random.default_rng(seed).integers(0, 256, size=(h, w, 3), dtype=np.uint8)


def test_encode_decode_round_trip_rgb8():
    img = _rgb()
    enc, step, data = encode_image_rgb8(img)
    assert (enc, step, len(data)) == ("rgb8", 15, 60)
    out = decode_image(enc, 5, 4, step, data)
    assert out.dtype == np.uint8 and out.shape == (4, 5, 3)
    np.testing.assert_array_equal(out, img)
    out[0, 0, 0] ^= 1  # the decoded image is the caller's own, writable copy
    assert out.flags.writeable


@pytest.mark.parametrize("enc", ["bgr8", "rgba8", "bgra8"])
def test_colour_orders_and_alpha(enc):
    img = _rgb()
    if enc == "bgr8":
        raw = img[:, :, ::-1]
    else:
        alpha = np.full(img.shape[:2] + (1,), 7, np.uint8)
        raw = np.concatenate([img if enc == "rgba8" else img[:, :, ::-1], alpha], axis=2)
    raw = np.ascontiguousarray(raw)
    out = decode_image(enc, 5, 4, raw.shape[1] * raw.shape[2], raw.tobytes())
    np.testing.assert_array_equal(out, img)


def test_padded_rows_are_ignored():
    img = _rgb(3, 2)
    padded = np.zeros((3, 8), np.uint8)  # 6 bytes of pixels + 2 of padding per row
    padded[:, :6] = img.reshape(3, 6)
    padded[:, 6:] = 255
    np.testing.assert_array_equal(decode_image("rgb8", 2, 3, 8, padded.tobytes()), img)


def test_mono8_and_mono16_both_endiannesses():
    g = np.array([[0, 128, 255]], np.uint8)
    out = decode_image("mono8", 3, 1, 3, g.tobytes())
    np.testing.assert_array_equal(out, np.repeat(g[..., None], 3, axis=2))
    g16 = np.array([[0, 32896, 65535, 257]], np.uint16)
    expect = np.array([0, 128, 255, 1], np.uint8)
    for big in (0, 1):
        raw = g16.astype(">u2" if big else "<u2").tobytes()
        out = decode_image("mono16", 4, 1, 8, raw, is_bigendian=big)
        np.testing.assert_array_equal(out[0, :, 0], expect)
        np.testing.assert_array_equal(out[..., 0], out[..., 2])


def test_memoryview_and_bytearray_payloads():
    img = _rgb()
    _, step, data = encode_image_rgb8(img)
    np.testing.assert_array_equal(decode_image("rgb8", 5, 4, step, memoryview(data)), img)
    np.testing.assert_array_equal(decode_image("rgb8", 5, 4, step, bytearray(data)), img)


@pytest.mark.parametrize(
    "args, match",
    [
        (("32FC1", 5, 4, 20, bytes(80)), r"unsupported image encoding '32FC1'"),
        (("bayer_rggb8", 5, 4, 5, bytes(20)), r"unsupported image encoding 'bayer_rggb8'.*supported: rgb8"),
        (("rgb8", 0, 4, 15, bytes(0)), r"image size must be positive.*width=0"),
        (("rgb8", 5, 4, 14, bytes(56)), r"step 14 is smaller than one row of 5 px of rgb8 \(15 bytes\)"),
        (("rgb8", 5, 4, 15, bytes(59)), r"data has 59 bytes but step \* height = 15 \* 4 = 60"),
        (("rgb8", 5, 4, 15, bytes(61)), r"data has 61 bytes"),
        (("mono16", 5, 4, 11, bytes(44)), r"step 11 is not a multiple of the 2-byte channel size of mono16"),
    ],
)
def test_inconsistent_messages_name_the_problem(args, match):
    with pytest.raises(ImageDecodeError, match=match):
        decode_image(*args)


def test_encode_rejects_wrong_dtype_and_shape():
    with pytest.raises(ImageDecodeError, match="uint8"):
        encode_image_rgb8(np.zeros((2, 2, 3), np.float32))
    with pytest.raises(ImageDecodeError, match=r"\[H, W, 3\].*\(2, 2\)"):
        encode_image_rgb8(np.zeros((2, 2), np.uint8))


def test_supported_list_matches_interface():
    assert set(SUPPORTED_ENCODINGS) == {"rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16"}
