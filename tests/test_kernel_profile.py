"""benchmarks/kernel_profile.py: kernel names -> coarse classes (first match wins)."""

from conftest import load_script


def _mod():
    return load_script("benchmarks/kernel_profile.py")


def test_classes_of_gpu_kernel_names():
    kp = _mod()
    cases = {
        # cuDNN convolutions carry "cudnn", "xmma" and "gemm" in their names: still convolutions
        "sm90_xmma_fprop_implicit_gemm_bf16bf16_bf16f32_f32_nhwckrsc_nhwc_tilesize128x128x64_cudnn": "convolution",
        "sm80_xmma_dgrad_implicit_gemm_indexed_bf16bf16_cudnn": "convolution",
        # XLA fusions whose names contain "convert" are not convolutions
        "loop_compare_convert_multiply_select_fusion": "elementwise/fusion",
        "uva_flash_attention_dkdv__1": "attention",
        "cudnn_generated_fort_native_sdpa_sm90_flash_fprop_wgmma_f16_knob_7": "attention",
        "nvjet_sm90_tst_256x128_64x4_1x2_h_bz_coopA_TNT": "matmul",
        "gemm_fusion_dot_12": "matmul",
        "input_add_reduce_fusion_13": "reduction",
        "threefry2x32": "rng",
        "something_else": "other",
    }
    for name, cls in cases.items():
        assert kp.classify(name) == cls, name
