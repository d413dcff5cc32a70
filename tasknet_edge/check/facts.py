"""Edge TPU facts in one place: the on-chip parameter budget, the emulated compiler's identity, the op
versions it parses and maps, the supported operations with the documentation line behind each, the size
limits the emulation assumes, and the constants of the latency ESTIMATE.  Sources: shared/notes/edgetpu.md
(Coral documentation, the google-coral/edgetpu issue tracker, coral.ai/docs/edgetpu/benchmarks) and the real
compiler's output on Coral's own models (tests/data/coral/).

Plain data, importable without numpy or torch: the CLI reads defaults from here at start-up, and the other
modules of ``tasknet_edge.check`` turn these facts into rules.
"""

from __future__ import annotations

import math

KIB = 1024
MIB = 1024 * 1024


def format_size(nbytes: float) -> str:
    """Sizes the way edgetpu_compiler prints them: MiB / KiB / B with two decimals."""
    if nbytes >= MIB:
        return f"{nbytes / MIB:.2f}MiB"
    if nbytes >= KIB:
        return f"{nbytes / KIB:.2f}KiB"
    return f"{nbytes:.2f}B"


# On-chip memory is 8 MB; the room the real compiler offers parameters varies by model (real logs: usually
# 6.9-7.9 MiB, sometimes 1.1-1.9 MiB).  6 MiB is a conservative default; every command lets a user change it.
DEFAULT_ON_CHIP_BUDGET_MIB = 6.0
DEFAULT_ON_CHIP_BUDGET_BYTES = int(DEFAULT_ON_CHIP_BUDGET_MIB * MIB)

EMULATED_COMPILER_VERSION = "16.0.384591198"  # the last edgetpu_compiler release; embeds a TF ~2.5 TFLite

ON_CHIP_SRAM_BYTES = 8 * MIB  # coral.ai: 8 MB on-chip SRAM shared by cached parameters and activations

# The one rule for an on-chip parameter budget, in every command and in the library: no real compiler offers
# parameters no room at all, and none offers more than the SRAM.
BUDGET_RULE = "more than 0 and at most 8 MiB (the Edge TPU has 8 MiB of on-chip SRAM)"


def valid_budget_bytes(nbytes: object) -> bool:
    """Whether ``nbytes`` is a budget :data:`BUDGET_RULE` allows (a finite number, not a bool)."""
    return (isinstance(nbytes, int | float) and not isinstance(nbytes, bool) and math.isfinite(nbytes)
            and 0 < nbytes <= ON_CHIP_SRAM_BYTES)

# --- statuses, spelled exactly as in real edgetpu_compiler logs ------------------------------------------
MAPPED = "Mapped to Edge TPU"
SUBGRAPH = "More than one subgraph is not supported"
UNSPECIFIED = "Operation is otherwise supported, but not mapped due to some unspecified limitation"
DATA_TYPE = "Operation is working on an unsupported data type"
NOT_SUPPORTED = "Operation not supported"
VERSION = "Operation version not supported"
RANK = "Tensor has unsupported rank (up to 3 innermost dimensions mapped)"

# --- model-level requirements (coral.ai/docs/edgetpu/models-intro#model-requirements) ---------------------
DOC_QUANTIZED = ("models-intro: 'Tensor parameters are quantized (8-bit fixed-point numbers; int8 or uint8)'; "
                 "biases int32")
DOC_STATIC = "models-intro: 'Tensor sizes are constant at compile-time (no dynamic sizes)'"
DOC_CONSTANT = "models-intro: 'Model parameters (such as bias tensors) are constant at compile-time'"
DOC_RANK = ("models-intro: 'Tensors are either 1-, 2-, or 3-dimensional. If a tensor has more than 3 dimensions, "
            "then only the 3 innermost dimensions may have a size greater than 1'")
DOC_SUPPORTED = "models-intro: 'The model uses only the operations supported by the Edge TPU'"
# How the graph is split.  Coral (compiler docs, quoted in edgetpu #663): the compiler maps ops until it meets
# one it cannot map; that op and the ops that depend on it run on the CPU.  The real compiler's output on
# DeepLab v3 (tests/data/coral/) shows what "depend" means: the CONV_2D 'aspp0' that comes after the unmapped
# 1x1->33x33 RESIZE_BILINEAR in file order, but does not read its output, stays in the Edge TPU subgraph, while
# the CONCATENATION that reads it and everything downstream run on the CPU ("More than one subgraph is not
# supported", maintainer in #461).  So: an op runs on the CPU when it cannot be mapped or when one of its
# inputs comes from a CPU op; every other op maps, whatever its position in the file.
DOC_PARTITION = ("models-intro (compiling) and edgetpu #663/#461: the Edge TPU subgraph ends at the first op "
                 "that cannot be mapped, and the ops after it run on the CPU; the real compiler's DeepLab output "
                 "shows 'after' means 'reading its output' (tests/data/coral)")

# --- op versions the last compiler can parse ---------------------------------------------------------------
# edgetpu_compiler 16.0.384591198 embeds a TF ~2.5 TFLite.  Its BuiltinOpResolver refuses any newer op version
# with "Didn't find op for builtin opcode 'X' version 'N'" and the compiler then prints "Invalid model" /
# "Model could not be parsed" (google-coral/edgetpu #631: CONV_2D v6 from TF 2.9; libedgetpu #71: EXP v2;
# #845: TRANSPOSE_CONV v4; #879: QUANTIZE v3).  Each maximum below is the highest version that
# tensorflow/lite/tools/versioning/runtime_version.cc maps to a minimum runtime <= "2.5.0" (so the version
# shipped in the TF 2.5.0 kernels/register.cc AddBuiltin calls); the comment names the first version it
# refuses and the runtime that introduced it.  Ops absent here did not exist in TF 2.5's resolver.
# Entries are (min_version, max_version).
OP_VERSIONS: dict[str, tuple[int, int]] = {
    "ABS": (1, 3),  # v4: 2.6.0
    "ADD": (1, 3),  # v4: 2.6.0
    "ADD_N": (1, 1),
    "ARG_MAX": (1, 2),  # v3: 2.9.0
    "ARG_MIN": (1, 2),  # v3: 2.9.0
    "AVERAGE_POOL_2D": (1, 3),
    "BATCH_MATMUL": (1, 4),  # v4: 2.5.0
    "BATCH_TO_SPACE_ND": (1, 3),
    "BIDIRECTIONAL_SEQUENCE_LSTM": (1, 3),
    "BIDIRECTIONAL_SEQUENCE_RNN": (1, 3),
    "BROADCAST_TO": (2, 3),  # v1 was rolled back; register.cc registers 2..3
    "CALL_ONCE": (1, 1),
    "CAST": (1, 1),  # v2: 2.7.0
    "CEIL": (1, 1),
    "COMPLEX_ABS": (1, 1),
    "CONCATENATION": (1, 3),
    "CONV_2D": (1, 5),  # v5: 2.4.0; v6: 2.9.0 (#631)
    "CONV_3D": (1, 1),
    "COS": (1, 1),
    "CUMSUM": (1, 1),
    "DENSIFY": (1, 1),
    "DEPTH_TO_SPACE": (1, 2),  # v2: 2.5.0
    "DEPTHWISE_CONV_2D": (1, 6),  # v6: 2.3.0; v7 later
    "DEQUANTIZE": (1, 4),  # v5: 2.7.0
    "DIV": (1, 2),
    "ELU": (1, 1),
    "EMBEDDING_LOOKUP": (1, 3),
    "EMBEDDING_LOOKUP_SPARSE": (1, 1),
    "EQUAL": (1, 3),
    "EXP": (1, 1),  # v2 later (libedgetpu #71)
    "EXPAND_DIMS": (1, 1),
    "FAKE_QUANT": (1, 2),
    "FILL": (1, 3),  # v3: 2.5.0
    "FLOOR": (1, 1),
    "FLOOR_DIV": (1, 2),
    "FLOOR_MOD": (1, 1),
    "FULLY_CONNECTED": (1, 9),  # v9: 2.3.0; v10+ later
    "GATHER": (1, 5),  # v5: 2.5.0
    "GATHER_ND": (1, 3),  # v3: 2.5.0
    "GREATER": (1, 2),
    "GREATER_EQUAL": (1, 2),
    "HARD_SWISH": (1, 1),
    "HASHTABLE": (1, 1),
    "HASHTABLE_FIND": (1, 1),
    "HASHTABLE_IMPORT": (1, 1),
    "HASHTABLE_LOOKUP": (1, 1),
    "HASHTABLE_SIZE": (1, 1),
    "IF": (1, 1),
    "IMAG": (1, 1),
    "L2_NORMALIZATION": (1, 2),
    "L2_POOL_2D": (1, 1),
    "LEAKY_RELU": (1, 2),
    "LESS": (1, 2),
    "LESS_EQUAL": (1, 2),
    "LOCAL_RESPONSE_NORMALIZATION": (1, 1),
    "LOG": (1, 1),
    "LOG_SOFTMAX": (1, 2),
    "LOGICAL_AND": (1, 1),
    "LOGICAL_NOT": (1, 1),
    "LOGICAL_OR": (1, 1),
    "LOGISTIC": (1, 3),
    "LSH_PROJECTION": (1, 1),
    "LSTM": (1, 4),
    "MATRIX_DIAG": (1, 1),
    "MATRIX_SET_DIAG": (1, 1),
    "MAX_POOL_2D": (1, 3),
    "MAXIMUM": (1, 4),
    "MEAN": (1, 3),
    "MINIMUM": (1, 4),
    "MIRROR_PAD": (1, 2),
    "MUL": (1, 4),  # v5: 2.6.0
    "NEG": (1, 1),
    "NON_MAX_SUPPRESSION_V4": (1, 1),
    "NON_MAX_SUPPRESSION_V5": (1, 1),
    "NOT_EQUAL": (1, 3),
    "ONE_HOT": (1, 1),
    "PACK": (1, 3),
    "PAD": (1, 3),  # v4: 2.6.0
    "PADV2": (1, 3),  # v4: 2.6.0
    "POW": (1, 1),
    "PRELU": (1, 1),
    "QUANTIZE": (1, 2),  # v3: 2.7.0 (#879)
    "RANGE": (1, 1),
    "RANK": (1, 1),
    "REAL": (1, 1),
    "REDUCE_ANY": (1, 1),
    "REDUCE_MAX": (1, 3),  # v3: 2.5.0
    "REDUCE_MIN": (1, 3),  # v3: 2.5.0
    "REDUCE_PROD": (1, 1),  # v2: 2.6.0
    "RELU": (1, 3),  # v3: 2.5.0
    "RELU6": (1, 3),  # v3: 2.5.0
    "RELU_N1_TO_1": (1, 1),
    "RESHAPE": (1, 1),
    "RESIZE_BILINEAR": (1, 4),  # v4: 2.5.0
    "RESIZE_NEAREST_NEIGHBOR": (1, 4),
    "REVERSE_SEQUENCE": (1, 1),
    "REVERSE_V2": (1, 3),
    "RFFT2D": (1, 1),
    "RNN": (1, 3),
    "ROUND": (1, 1),
    "RSQRT": (1, 2),  # v2: 2.5.0
    "SCATTER_ND": (1, 1),
    "SEGMENT_SUM": (1, 1),
    "SELECT": (1, 2),
    "SELECT_V2": (1, 1),
    "SHAPE": (1, 1),
    "SIN": (1, 1),
    "SKIP_GRAM": (1, 1),
    "SLICE": (1, 5),  # v5: 2.5.0
    "SOFTMAX": (1, 3),
    "SPACE_TO_BATCH_ND": (1, 3),
    "SPACE_TO_DEPTH": (1, 2),
    "SPARSE_TO_DENSE": (1, 3),
    "SPLIT": (1, 4),
    "SPLIT_V": (1, 2),
    "SQRT": (1, 1),
    "SQUARE": (1, 1),
    "SQUARED_DIFFERENCE": (1, 2),  # v2: 2.5.0
    "SQUEEZE": (1, 2),  # v2: 2.5.0
    "STRIDED_SLICE": (1, 5),  # v5: 2.5.0; v6: 2.6.0
    "SUB": (1, 5),
    "SUM": (1, 2),
    "SVDF": (1, 4),
    "TANH": (1, 3),
    "TILE": (1, 2),  # v3: 2.8.0
    "TOPK_V2": (1, 2),
    "TRANSPOSE": (1, 5),  # v5: 2.4.0
    "TRANSPOSE_CONV": (1, 3),  # v4 later (#845)
    "UNIDIRECTIONAL_SEQUENCE_LSTM": (1, 3),
    "UNIDIRECTIONAL_SEQUENCE_RNN": (1, 3),
    "UNIQUE": (1, 1),
    "UNPACK": (1, 4),
    "WHERE": (1, 1),  # v2: 2.8.0
    "WHILE": (1, 1),
    "ZEROS_LIKE": (1, 1),
}

# --- op versions the compiler parses but the Edge TPU does not map ---------------------------------------
# "Operation version not supported" (a per-op status, not a rejection).  Only versions with public evidence:
# RESIZE_* v3 is the version TFLite gives a resize with half_pixel_centers=True (TF 2.x tf.image.resize and
# Keras UpSampling2D); compilers 14-16 leave it on the CPU with that status (edgetpu #206, #396, #420;
# edge-tpu-tiny-yolo #10).  v4 is the int16 variant.
MAPPED_OP_VERSIONS: dict[str, int] = {
    "RESIZE_BILINEAR": 2,
    "RESIZE_NEAREST_NEIGHBOR": 2,
}

# --- what the Edge TPU maps: Coral's supported-operations table (models-intro#supported-operations, mirrored
# on Axis ARTPEC-7 docs), one documentation line per op; quoted text is the table's, text in parentheses is
# this project's reading of it.  check/rules.py registers exactly one rule per key.
SUPPORTED_OPS: dict[str, str] = {
    "ADD": "ADD: no constraints listed",
    "SUB": "SUB: no constraints listed",
    "MUL": "MUL: no constraints listed",
    "MAXIMUM": "MAXIMUM: no constraints listed",
    "MINIMUM": "MINIMUM: no constraints listed",
    "LOGISTIC": "LOGISTIC: no constraints listed",
    "TANH": "TANH: no constraints listed",
    "RELU": "RELU: no constraints listed",
    "RELU6": "RELU6: no constraints listed",
    "RELU_N1_TO_1": "RELU_N1_TO_1: no constraints listed",
    "L2_NORMALIZATION": "L2_NORMALIZATION: no constraints listed",
    "SLICE": "SLICE: no constraints listed",
    "SPACE_TO_DEPTH": "SPACE_TO_DEPTH: no constraints listed",
    "AVERAGE_POOL_2D": "AVERAGE_POOL_2D: 'No fused activation function'",
    "MAX_POOL_2D": "MAX_POOL_2D: 'No fused activation function'",
    "CONCATENATION": "CONCATENATION: 'No fused activation function. If any input is a compile-time constant "
                     "tensor, there must be only 2 inputs, and this constant tensor must be all zeroes'",
    "CONV_2D": "CONV_2D: 'Must use the same dilation in x and y dimensions'",
    "DEPTHWISE_CONV_2D": "DEPTHWISE_CONV_2D: 'Dilated conv kernels are not supported' beyond equal x/y "
                         "dilation (same rule as CONV_2D in later table revisions)",
    "FULLY_CONNECTED": "FULLY_CONNECTED: 'Only the default format is supported for fully-connected weights. "
                       "Output tensor is one-dimensional' (a 2-D output is refused, edgetpu #27)",
    "MEAN": "MEAN: 'No reduction in batch dimension. Supports reduction along x- and/or y-dimensions only', "
            "z only with a multiple of 4 channels",
    "SUM": "SUM: 'No reduction in batch dimension'",
    "REDUCE_MAX": "REDUCE_MAX: 'No reduction in batch dimension'",
    "REDUCE_MIN": "REDUCE_MIN: 'No reduction in batch dimension'",
    "PAD": "PAD: 'No padding in batch dimension'",
    "PACK": "PACK: 'No packing in batch dimension'",
    "SPLIT": "SPLIT: 'No splitting in batch dimension'",
    "PRELU": "PRELU: 'Alpha needs to be 1-dimensional (only the innermost dimension can be >1 size)'",
    "LSTM": "LSTM: 'Unidirectional LSTM only' (int16 cell state allowed)",
    "UNIDIRECTIONAL_SEQUENCE_LSTM": "UNIDIRECTIONAL_SEQUENCE_LSTM: 'Unidirectional LSTM only'",
    "RESHAPE": "RESHAPE: 'Certain reshapes might not be mapped for large tensor sizes'",
    "RESIZE_BILINEAR": "RESIZE_BILINEAR: 'Input/output is a 3-dimensional tensor. Depending on input/output "
                       "size, this operation may not be mapped to the Edge TPU to avoid loss in precision'",
    "RESIZE_NEAREST_NEIGHBOR": "RESIZE_NEAREST_NEIGHBOR: 'Input/output is a 3-dimensional tensor. Depending on "
                               "input/output size, this operation may not be mapped to the Edge TPU to avoid "
                               "loss in precision'",
    "SOFTMAX": "SOFTMAX: 'Supports only 1-D input tensor with a max of 16,000 elements'",
    "SQUEEZE": "SQUEEZE: only leading 1-dimensions may be squeezed (Coral table); read here as: every "
               "squeezed axis lies in the leading run of 1s, e.g. [1,1,1,16] over axes 1,2",
    "STRIDED_SLICE": "STRIDED_SLICE: 'Supported only when all strides are equal to 1 (that is, effectively a "
                     "Slice op), and with ellipsis-axis-mask == 0, and new-axis-max == 0'",
    "EXPAND_DIMS": "EXPAND_DIMS: no constraints listed (runtime 13+)",
    "QUANTIZE": "QUANTIZE: no constraints listed (runtime 13+)",
    "TRANSPOSE_CONV": "TRANSPOSE_CONV: no constraints listed (runtime 13+)",
    "RSQRT": "RSQRT: no constraints listed (runtime 14+)",
    "SQUARED_DIFFERENCE": "SQUARED_DIFFERENCE: no constraints listed (runtime 14+)",
    "TRANSPOSE": "TRANSPOSE: listed since runtime 14, but real compilers disagree on mapping it (edgetpu #193, "
                 "#317); treated as restricted to moves of unit dimensions",
}
SOFTMAX_MAX_ELEMENTS = 16_000
MEAN_Z_MULTIPLE = 4

# --- parameter caching -----------------------------------------------------------------------------------
# The real compiler caches parameters per layer, all or nothing: a layer whose parameters do not fit in the
# room left streams entirely (Coral compiler docs, "parameter data caching"; edgetpu #518 for co-compilation).
# The order in which it fills the cache is not public.  The emulation assumes execution order, first fit (a
# later, smaller layer may still be cached), so its on-chip/off-chip split is one plausible packing: any
# packing streams at least max(0, parameters - room), reported beside it as the lower bound.
CACHING_MODEL = ("per layer, all or nothing, first fit in execution order (ASSUMED order; the real compiler's "
                 "is not public); off-chip bytes are at least max(0, parameters - budget) under any packing")

# --- RESIZE_*: what the documentation leaves unspecified ("depending on input/output size, this operation may
# not be mapped ... to avoid loss in precision").  The emulation's rule, each part pinned by the evidence in
# RESIZE_EVIDENCE (tests rebuild every row and require the rule to reproduce it):
# - the sampling grid: every resized axis must be unchanged or an integer multiple/divisor of the input
#   (with align_corners the corner-to-corner spans, out-1 and in-1, and a 1-pixel axis has no span, so
#   DeepLab's 1x1 -> 33x33 with align_corners stays on the CPU while integer x2 upsampling maps);
# - the output size: at most RESIZE_MAX_OUTPUT_BYTES (half the 8 MiB SRAM), a boundary put between the largest
#   output seen mapped (512 KiB, #31) and the smallest seen refused on its own (8 MiB, #31; the final upscale
#   of a cityscapes DeepLab on compiler 16, ~4.8 MiB for the family's 19 classes at 513x513, pair not held);
# - half_pixel_centers (op version 3) is "Operation version not supported" (MAPPED_OP_VERSIONS).
# The upscale factor alone does not decide: compiler 16 maps a resize of more than x8 on a small tensor in a
# cityscapes EdgeTPU-DeepLab (pair not held) while keeping DeepLab-pascal's x33 from one pixel on the CPU.
RESIZE_MAX_OUTPUT_BYTES = ON_CHIP_SRAM_BYTES // 2

# (source, op, input HxW, output HxW, channels, align_corners, half_pixel_centers, where it ran on its own merits)
RESIZE_EVIDENCE: tuple[tuple[str, str, tuple[int, int], tuple[int, int], int, bool, bool, str], ...] = (
    ("deeplabv3_mnv2_pascal_quant pair (tests/data/coral), op 63", "RESIZE_BILINEAR", (1, 1), (33, 33), 256,
     True, False, "cpu"),
    ("edgetpu #31: Keras UpSampling2D(bilinear) after a 512x512 input", "RESIZE_BILINEAR", (256, 256),
     (512, 512), 32, False, False, "cpu"),
    ("edgetpu #31: the same model at 128x128", "RESIZE_BILINEAR", (64, 64), (128, 128), 32, False, False,
     "edgetpu"),
    ("edgetpu #206: TF 2.4 nearest resize (half_pixel_centers, op version 3), 1x4x834x128 -> 1x4x1668x128",
     "RESIZE_NEAREST_NEIGHBOR", (4, 834), (4, 1668), 128, False, True, "cpu"),
)

# What the emulation ASSUMES where Coral's documentation is silent, and what each assumption rests on.  The
# report lists these; every rule that applies one names it in its reason.
ASSUMPTIONS: tuple[tuple[str, str, str], ...] = (
    ("partition", "an op runs on the CPU when it cannot be mapped or reads a CPU op's output; ops that do not "
     "depend on one map, wherever they are in the file",
     "deeplabv3_mnv2_pascal_quant pair: CONV_2D 'aspp0' after the unmapped resize in file order maps; the "
     "CONCATENATION that reads the resize and all after it run on the CPU (edgetpu #663, #461)"),
    ("quantize", "a QUANTIZE between int8 and uint8 (static requantization) maps; only QUANTIZE of a float model "
     "input runs on the CPU, without pulling the graph along (as DEQUANTIZE to a float model output does)",
     "Coral's table lists QUANTIZE; mobilenet_edgetpu_0.75_224_post_training_quant pair "
     "(../shared/coral-golden): its uint8 -> int8 input QUANTIZE and int8 -> uint8 output QUANTIZE are inside "
     "the edgetpu-custom-op; real compiler 16 maps a pose model's uint8 -> int8 input QUANTIZE with its "
     "backbone (a pair not held here, compared op by op)"),
    ("resize-grid", "RESIZE_* maps only when each resized axis keeps its size or scales by an integer (with "
     "align_corners: the spans out-1 and in-1; a 1-pixel axis has none)",
     "RESIZE_EVIDENCE: deeplabv3_mnv2_pascal_quant pair (1x1 -> 33x33, align_corners, CPU), edgetpu #31 (x2 "
     "maps); Coral's table ('depending on input/output size ... to avoid loss in precision')"),
    ("resize-size", f"RESIZE_* outputs above {RESIZE_MAX_OUTPUT_BYTES // MIB} MiB stay on the CPU",
     "RESIZE_EVIDENCE: edgetpu #31 (512 KiB maps, 8 MiB refused); compiler 16 keeps the final upscale of a "
     "cityscapes DeepLab on the CPU and maps its smaller resizes (a pair not held here; ~4.8 MiB assumes the model "
     "family's 19 classes at 513x513, not read from the file)"),
    ("resize-version", "RESIZE_* op version 3 (half_pixel_centers) is 'Operation version not supported'",
     "edgetpu #206, #396, #420; edge-tpu-tiny-yolo #10 (compilers 14-16)"),
    ("transpose", "TRANSPOSE maps only when it moves unit dimensions",
     "conflicting reports: edgetpu #193 (not supported), #317 (mapped in some models)"),
    ("squeeze", "SQUEEZE maps when every squeezed axis lies in the leading run of 1s",
     "Coral's table ('only leading 1-dimensions'), read literally"),
    ("fully-connected", "FULLY_CONNECTED with more than one output row stays on the CPU",
     "Coral's table ('output tensor is one-dimensional'); edgetpu #27"),
    ("caching", "parameters are cached per layer, all or nothing, first fit in execution order",
     "Coral compiler docs (parameter data caching, per layer); edgetpu #518; the fill order is not public"),
)

# What to change, for operations that cut the graph.
GENERIC_HINT = ("replace it with supported operations, or move it past the robot/server cut so the server "
                "runs it (supported list: g.co/coral/model-reqs)")
HINTS: dict[str, str] = {
    "HARD_SWISH": "use RELU/RELU6 or LOGISTIC+MUL (swish) instead of hard-swish",
    "LEAKY_RELU": "use RELU/RELU6, or PRELU with a 1-D alpha, instead of leaky ReLU",
    "ELU": "use RELU/RELU6 or LOGISTIC+MUL instead of ELU",
    "GELU": "use RELU/RELU6 or LOGISTIC+MUL instead of GELU",
    "EXP": "avoid EXP on the robot side: use LOGISTIC/TANH, or move it past the cut",
    "GATHER": "index with SLICE/STRIDED_SLICE using constant bounds, or move the lookup past the cut",
    "GATHER_ND": "index with SLICE/STRIDED_SLICE using constant bounds, or move the lookup past the cut",
    "DEQUANTIZE": "keep the graph int8 end to end (full-integer quantization, int8/uint8 inference_input_type "
                  "and inference_output_type); no float island inside the model",
    "DIV": "multiply by a constant reciprocal (MUL) instead of dividing",
    "SPLIT_V": "use SPLIT into equal parts, or SLICE/STRIDED_SLICE",
    "PADV2": "use PAD (zero padding)",
    "MIRROR_PAD": "use PAD (zero padding)",
    "BATCH_MATMUL": "use FULLY_CONNECTED with constant weights, or a 1x1 CONV_2D",
    "CAST": "keep tensors int8 end to end; remove the cast",
    "SQRT": "use RSQRT (and MUL) instead of SQRT",
    "FLOOR_MOD": "move it past the cut; the Edge TPU has no modulo",
    "REVERSE_V2": "reverse the data on the host or past the cut",
    "DEPTH_TO_SPACE": "use TRANSPOSE_CONV or RESIZE_NEAREST_NEIGHBOR for upsampling",
    "BIDIRECTIONAL_SEQUENCE_LSTM": "use a unidirectional LSTM",
    "SHAPE": "give the model a fixed batch size (e.g. Input(batch_size=1)) so shapes fold to constants",
    "ARG_MAX": "take the arg-max on the host (or past the cut); the Edge TPU has no arg-max",
    "CUSTOM": "custom operations never run on the Edge TPU; replace it with builtin supported operations, or "
              "keep it as the last step (it then runs on the CPU after the Edge TPU subgraph)",
}

# Inputs that hold shapes, axes or indices: they must be constant (static shapes) and are not parameters.
SHAPE_INPUTS: dict[str, tuple[int, ...]] = {
    "RESHAPE": (1,), "PAD": (1,), "MEAN": (1,), "SUM": (1,), "REDUCE_MAX": (1,), "REDUCE_MIN": (1,),
    "SLICE": (1, 2), "STRIDED_SLICE": (1, 2, 3), "RESIZE_BILINEAR": (1,), "RESIZE_NEAREST_NEIGHBOR": (1,),
    "TRANSPOSE": (1,), "SPLIT": (0,), "EXPAND_DIMS": (1,), "TRANSPOSE_CONV": (0,),
}
# Weights and biases must be constant: the Edge TPU caches them, it cannot take them as activations.
WEIGHT_INPUTS: dict[str, tuple[int, ...]] = {
    "CONV_2D": (1, 2), "DEPTHWISE_CONV_2D": (1, 2), "FULLY_CONNECTED": (1, 2), "TRANSPOSE_CONV": (1, 3),
    "PRELU": (1,),
}
BIAS_INPUT: dict[str, int] = {"CONV_2D": 2, "DEPTHWISE_CONV_2D": 2, "FULLY_CONNECTED": 2, "TRANSPOSE_CONV": 3}
LSTM_OPS = frozenset({"LSTM", "UNIDIRECTIONAL_SEQUENCE_LSTM"})

# --- Edge TPU latency ESTIMATE -------------------------------------------------------------------------
# t = MACs / EDGETPU_MACS_PER_S + (max(0, param_bytes - budget) + input_bytes + output_bytes) / USB_BYTES_PER_S
# EDGETPU_MACS_PER_S: calibrated on Coral's published latencies (coral.ai/docs/edgetpu/benchmarks, USB 3
#   host): MobileNet v1 (569 M MACs, Howard et al. 2017) 2.4 ms, MobileNet v2 (300 M MACs, Sandler et al.
#   2018) 2.6 ms; after taking off the 224x224x3 input transfer (0.38 ms) that is 0.28 and 0.135 T MAC/s,
#   geometric mean ~0.2 T MAC/s (shared/notes/edgetpu.md: "effective about 0.1-0.25 T MAC/s").
# USB_BYTES_PER_S: ASSUMED practical USB 3 bulk throughput (5 Gbit/s link, ~400 MB/s usable); parameters
#   that do not fit the on-chip cache are streamed over it on every inference.  USB 2 hosts are ~4x
#   slower (edgetpu #151, #497): pass usb_bytes_per_s=100e6.
# Check: ResNet-50 (4.1 G MACs, 25.6 M params, ~19 MB past a 6 MiB cache) -> 20.5 + 48 + 0.4 = ~69 ms
#   against Coral's 49 ms: this is an order-of-magnitude figure, not a measurement.
EDGETPU_MACS_PER_S = 0.2e12
USB_BYTES_PER_S = 400e6
EDGETPU_MODEL = {
    "formula": "ms = 1e3 * (robot_macs / macs_per_s + (max(0, robot_param_bytes_int8 - budget_bytes) "
               "+ input_bytes + payload_bytes) / usb_bytes_per_s)",
    "macs_per_s": EDGETPU_MACS_PER_S,
    "usb_bytes_per_s": USB_BYTES_PER_S,
    "sources": "macs_per_s calibrated to coral.ai/docs/edgetpu/benchmarks (MobileNet v1 2.4 ms / 569 M MACs, "
               "v2 2.6 ms / 300 M MACs, USB 3); usb_bytes_per_s assumed (USB 3 bulk); budget per "
               "shared/notes/edgetpu.md; ResNet-50 check gives ~69 ms vs 49 ms measured",
    "caveats": "ESTIMATE: ignores ops that fall back to the CPU, activation limits, compiler caching decisions",
}


def edgetpu_estimate_ms(macs: int, param_bytes: int, input_bytes: int, output_bytes: int, *,
                        budget_bytes: int = DEFAULT_ON_CHIP_BUDGET_BYTES, macs_per_s: float = EDGETPU_MACS_PER_S,
                        usb_bytes_per_s: float = USB_BYTES_PER_S) -> float:
    """Edge TPU latency ESTIMATE in ms (formula and sources: ``EDGETPU_MODEL``)."""
    streamed = max(0, param_bytes - budget_bytes)
    return 1e3 * (macs / macs_per_s + (streamed + input_bytes + output_bytes) / usb_bytes_per_s)
