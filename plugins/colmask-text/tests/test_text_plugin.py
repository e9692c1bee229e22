"""colmask-text: tiny random SAM3 and GroundingDINO + SAM models, saved with
save_pretrained and loaded back through the segmenter, offline. Random weights
prove the plumbing only (loading, prompt, union of instances), not mask quality."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
pytest.importorskip("colmask_text", reason="plugins/colmask-text is not installed")

from colmask_text import segmenter as text_segmenter  # noqa: E402
from colmask_text.segmenter import TextPromptSegmenter, grounding_text  # noqa: E402

from colmask.errors import ColmaskError  # noqa: E402
from colmask.images import list_images  # noqa: E402
from colmask.masks.postprocess import PRESETS  # noqa: E402

H, W = 60, 80


def _clip_tokenizer():
    """A CLIP BPE tokenizer with a 60-entry vocabulary that spells "hook" as one token."""
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for ch in "abcdefghijklmnopqrstuvwxyz":
        vocab[ch] = len(vocab)
        vocab[ch + "</w>"] = len(vocab)
    for piece in ("ho", "ok</w>", "hook</w>"):
        vocab[piece] = len(vocab)
    merges = [("h", "o"), ("o", "k</w>"), ("ho", "ok</w>")]
    return transformers.CLIPTokenizerFast(
        vocab=vocab, merges=merges, unk_token="<|endoftext|>", bos_token="<|startoftext|>",
        eos_token="<|endoftext|>", pad_token="<|endoftext|>",
    )


@pytest.fixture(scope="module")
def sam3_dir(tmp_path_factory):
    pytest.importorskip("torchvision")
    config = transformers.Sam3Config(
        vision_config={
            "backbone_config": {
                "model_type": "sam3_vit_model", "hidden_size": 32, "intermediate_size": 64,
                "num_hidden_layers": 2, "num_attention_heads": 2, "image_size": 112,
                "patch_size": 14, "window_size": 4, "global_attn_indexes": [1],
                "pretrain_image_size": 112,
            },
            "fpn_hidden_size": 32, "backbone_feature_sizes": [[32, 32], [16, 16], [8, 8]],
        },
        text_config={
            "vocab_size": 100, "hidden_size": 32, "intermediate_size": 64, "projection_dim": 32,
            "num_hidden_layers": 1, "num_attention_heads": 2, "max_position_embeddings": 32,
            "bos_token_id": 0, "eos_token_id": 1, "pad_token_id": 1,
        },
        geometry_encoder_config={"hidden_size": 32, "num_layers": 1, "num_attention_heads": 2,
                                 "intermediate_size": 64},
        detr_encoder_config={"hidden_size": 32, "num_layers": 1, "num_attention_heads": 2,
                             "intermediate_size": 64},
        detr_decoder_config={"hidden_size": 32, "num_layers": 1, "num_queries": 10,
                             "num_attention_heads": 2, "intermediate_size": 64},
        mask_decoder_config={"hidden_size": 32, "num_attention_heads": 2},
    )
    folder = tmp_path_factory.mktemp("sam3")
    torch.manual_seed(0)
    transformers.Sam3Model(config).save_pretrained(folder)
    processor = transformers.Sam3Processor(
        image_processor=transformers.Sam3ImageProcessor(size={"height": 112, "width": 112}),
        tokenizer=_clip_tokenizer(),
    )
    processor.save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def grounding_dirs(tmp_path_factory):
    detector_config = transformers.GroundingDinoConfig(
        backbone_config={"model_type": "swin", "embed_dim": 16, "depths": [1, 1, 1, 1],
                         "num_heads": [1, 1, 1, 1], "window_size": 4, "image_size": 64,
                         "out_indices": [2, 3, 4]},
        text_config={"model_type": "bert", "vocab_size": 50, "hidden_size": 32,
                     "num_hidden_layers": 1, "num_attention_heads": 2, "intermediate_size": 64,
                     "max_position_embeddings": 64},
        d_model=32, encoder_layers=1, decoder_layers=2, encoder_attention_heads=2,
        decoder_attention_heads=2, encoder_ffn_dim=64, decoder_ffn_dim=64, num_queries=10,
        max_text_len=16, encoder_n_points=2, decoder_n_points=2,
    )
    sam_config = transformers.SamConfig(
        vision_config={"hidden_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2,
                       "mlp_dim": 64, "image_size": 64, "patch_size": 16, "output_channels": 32,
                       "num_pos_feats": 16, "global_attn_indexes": [0], "window_size": 2},
        prompt_encoder_config={"hidden_size": 32, "image_size": 64, "patch_size": 16,
                               "mask_input_channels": 4},
        mask_decoder_config={"hidden_size": 32, "num_attention_heads": 2, "mlp_dim": 64,
                             "iou_head_hidden_dim": 32},
    )
    root = tmp_path_factory.mktemp("grounding")
    torch.manual_seed(0)
    transformers.GroundingDinoForObjectDetection(detector_config).save_pretrained(root / "gd")
    words = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "hook", "cable", "person"]
    transformers.GroundingDinoProcessor(
        image_processor=transformers.GroundingDinoImageProcessor(
            size={"shortest_edge": 64, "longest_edge": 96}
        ),
        tokenizer=transformers.BertTokenizerFast(vocab={w: i for i, w in enumerate(words)}),
    ).save_pretrained(root / "gd")
    transformers.SamModel(sam_config).save_pretrained(root / "sam")
    transformers.SamProcessor(
        image_processor=transformers.SamImageProcessor(
            size={"longest_edge": 64}, pad_size={"height": 64, "width": 64}
        )
    ).save_pretrained(root / "sam")
    return root / "gd", root / "sam"


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    folder = tmp_path_factory.mktemp("images")
    rng = np.random.default_rng(0)
    for i in range(2):
        cv2.imwrite(str(folder / f"f{i}.png"), rng.integers(0, 255, (H, W, 3), np.uint8))
    return list_images(folder)


def test_sam3_union_of_instances_matches_the_model_called_directly(sam3_dir, sequence):
    segmenter = TextPromptSegmenter(checkpoint=sam3_dir, threshold=0.0, device="cpu")
    assert segmenter.backend == "sam3"
    results = list(segmenter.segment(sequence))
    model = transformers.Sam3Model.from_pretrained(sam3_dir).eval()
    processor = transformers.Sam3Processor.from_pretrained(sam3_dir)
    for r in results:
        image = sequence.read(r.index)
        with torch.inference_mode():
            outputs = model(**processor(images=image, text="hook", return_tensors="pt"))
        (found,) = processor.post_process_instance_segmentation(
            outputs, threshold=0.0, mask_threshold=0.5, target_sizes=[(H, W)]
        )
        assert r.info["instances"] == len(found["masks"]) == 10  # every query kept at 0.0
        np.testing.assert_array_equal(r.occluder, found["masks"].bool().numpy().any(axis=0))
        assert r.occluder.shape == (H, W) and r.occluder.dtype == bool

    strict = TextPromptSegmenter(checkpoint=sam3_dir, threshold=1.0, device="cpu")
    empty, n = strict.segment_image(sequence.read(0))
    assert n == 0 and not empty.any()
    assert segmenter.report()["text_prompt"]["instances"] == 20


def test_grounding_sam_boxes_then_sam_masks(grounding_dirs, sequence):
    detector, sam = grounding_dirs
    segmenter = TextPromptSegmenter(detector=detector, sam=sam, box_threshold=0.0,
                                    text_threshold=0.0, device="cpu", backend="grounding-sam")
    image = sequence.read(0)
    occluder, n = segmenter.segment_image(image)
    assert n == 10 and occluder.shape == (H, W) and occluder.dtype == bool
    # the reference: SAM called on GroundingDINO's boxes directly
    det_model = transformers.GroundingDinoForObjectDetection.from_pretrained(detector).eval()
    det_proc = transformers.GroundingDinoProcessor.from_pretrained(detector)
    sam_model = transformers.SamModel.from_pretrained(sam).eval()
    sam_proc = transformers.SamProcessor.from_pretrained(sam)
    with torch.inference_mode():
        inputs = det_proc(images=image, text="hook.", return_tensors="pt")
        (found,) = det_proc.post_process_grounded_object_detection(
            det_model(**inputs), inputs["input_ids"], threshold=0.0, text_threshold=0.0,
            target_sizes=[(H, W)],
        )
        sam_inputs = sam_proc(images=image, input_boxes=[found["boxes"].tolist()],
                              return_tensors="pt")
        masks = sam_proc.image_processor.post_process_masks(
            sam_model(**sam_inputs, multimask_output=False).pred_masks,
            sam_inputs["original_sizes"], sam_inputs["reshaped_input_sizes"],
        )[0]
    np.testing.assert_array_equal(occluder, masks.numpy().reshape(-1, H, W).any(axis=0))

    none, n = TextPromptSegmenter(detector=detector, sam=sam, box_threshold=1.0,
                                  device="cpu").segment_image(image)
    assert n == 0 and not none.any()


def test_auto_backend_follows_torchvision_and_the_folders_given(
    grounding_dirs, tmp_path, monkeypatch
):
    detector, sam = grounding_dirs
    monkeypatch.setattr(text_segmenter, "has_torchvision", lambda: False)
    with pytest.raises(ColmaskError, match="SAM3 needs torchvision.*detector="):
        TextPromptSegmenter(checkpoint=tmp_path)
    assert TextPromptSegmenter(detector=detector, sam=sam).backend == "grounding-sam"
    with pytest.raises(ColmaskError, match="needs local models"):
        TextPromptSegmenter()


def test_bad_model_folders_are_named(grounding_dirs, tmp_path):
    detector, sam = grounding_dirs
    with pytest.raises(ColmaskError, match=f"{tmp_path} is not a transformers model folder"):
        TextPromptSegmenter(detector=tmp_path, sam=sam)
    with pytest.raises(ColmaskError, match=f"{sam} holds a 'sam' model, expected 'grounding-dino'"):
        TextPromptSegmenter(detector=sam, sam=sam)
    with pytest.raises(ColmaskError, match="valid: auto, sam3, grounding-sam"):
        TextPromptSegmenter(backend="sam4")


def test_loading_sets_the_hub_offline(grounding_dirs, monkeypatch):
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    TextPromptSegmenter(detector=grounding_dirs[0], sam=grounding_dirs[1])
    import os

    assert os.environ["HF_HUB_OFFLINE"] == "1"


def test_prompt_text_and_postprocessing_follow_the_paper():
    assert grounding_text("Hook") == "hook."
    assert grounding_text("hook, crane cable.") == "hook. crane cable."
    assert TextPromptSegmenter.postprocess == PRESETS["text-prompt"]
    assert (TextPromptSegmenter.postprocess.closing, TextPromptSegmenter.postprocess.opening) == (
        3, 3
    )
