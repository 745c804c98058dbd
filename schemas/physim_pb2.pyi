from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Job(_message.Message):
    __slots__ = ("job_id", "run", "kind", "index", "seed", "attempt", "payload", "lease_s", "grant_token")
    JOB_ID_FIELD_NUMBER: _ClassVar[int]
    RUN_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    INDEX_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    ATTEMPT_FIELD_NUMBER: _ClassVar[int]
    PAYLOAD_FIELD_NUMBER: _ClassVar[int]
    LEASE_S_FIELD_NUMBER: _ClassVar[int]
    GRANT_TOKEN_FIELD_NUMBER: _ClassVar[int]
    job_id: str
    run: str
    kind: str
    index: int
    seed: int
    attempt: int
    payload: bytes
    lease_s: float
    grant_token: bytes
    def __init__(self, job_id: _Optional[str] = ..., run: _Optional[str] = ..., kind: _Optional[str] = ..., index: _Optional[int] = ..., seed: _Optional[int] = ..., attempt: _Optional[int] = ..., payload: _Optional[bytes] = ..., lease_s: _Optional[float] = ..., grant_token: _Optional[bytes] = ...) -> None: ...

class ClaimRequest(_message.Message):
    __slots__ = ("worker_id", "kind", "max_jobs", "claimant", "render_backends")
    WORKER_ID_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    MAX_JOBS_FIELD_NUMBER: _ClassVar[int]
    CLAIMANT_FIELD_NUMBER: _ClassVar[int]
    RENDER_BACKENDS_FIELD_NUMBER: _ClassVar[int]
    worker_id: str
    kind: str
    max_jobs: int
    claimant: bytes
    render_backends: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, worker_id: _Optional[str] = ..., kind: _Optional[str] = ..., max_jobs: _Optional[int] = ..., claimant: _Optional[bytes] = ..., render_backends: _Optional[_Iterable[str]] = ...) -> None: ...

class ClaimReply(_message.Message):
    __slots__ = ("has_job", "job", "reason", "run", "more")
    HAS_JOB_FIELD_NUMBER: _ClassVar[int]
    JOB_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    RUN_FIELD_NUMBER: _ClassVar[int]
    MORE_FIELD_NUMBER: _ClassVar[int]
    has_job: bool
    job: Job
    reason: str
    run: str
    more: _containers.RepeatedCompositeFieldContainer[Job]
    def __init__(self, has_job: _Optional[bool] = ..., job: _Optional[_Union[Job, _Mapping]] = ..., reason: _Optional[str] = ..., run: _Optional[str] = ..., more: _Optional[_Iterable[_Union[Job, _Mapping]]] = ...) -> None: ...

class Lease(_message.Message):
    __slots__ = ("job_id", "worker_id", "attempt", "grant_token")
    JOB_ID_FIELD_NUMBER: _ClassVar[int]
    WORKER_ID_FIELD_NUMBER: _ClassVar[int]
    ATTEMPT_FIELD_NUMBER: _ClassVar[int]
    GRANT_TOKEN_FIELD_NUMBER: _ClassVar[int]
    job_id: str
    worker_id: str
    attempt: int
    grant_token: bytes
    def __init__(self, job_id: _Optional[str] = ..., worker_id: _Optional[str] = ..., attempt: _Optional[int] = ..., grant_token: _Optional[bytes] = ...) -> None: ...

class Result(_message.Message):
    __slots__ = ("job_id", "worker_id", "attempt", "status", "error", "retry_delay_s", "payload", "duration_s", "next_kind", "next_max_jobs", "grant_token")
    class Status(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        OK: _ClassVar[Result.Status]
        RETRY: _ClassVar[Result.Status]
        FATAL: _ClassVar[Result.Status]
        ERROR: _ClassVar[Result.Status]
        RELEASE: _ClassVar[Result.Status]
    OK: Result.Status
    RETRY: Result.Status
    FATAL: Result.Status
    ERROR: Result.Status
    RELEASE: Result.Status
    JOB_ID_FIELD_NUMBER: _ClassVar[int]
    WORKER_ID_FIELD_NUMBER: _ClassVar[int]
    ATTEMPT_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    RETRY_DELAY_S_FIELD_NUMBER: _ClassVar[int]
    PAYLOAD_FIELD_NUMBER: _ClassVar[int]
    DURATION_S_FIELD_NUMBER: _ClassVar[int]
    NEXT_KIND_FIELD_NUMBER: _ClassVar[int]
    NEXT_MAX_JOBS_FIELD_NUMBER: _ClassVar[int]
    GRANT_TOKEN_FIELD_NUMBER: _ClassVar[int]
    job_id: str
    worker_id: str
    attempt: int
    status: Result.Status
    error: str
    retry_delay_s: float
    payload: bytes
    duration_s: float
    next_kind: str
    next_max_jobs: int
    grant_token: bytes
    def __init__(self, job_id: _Optional[str] = ..., worker_id: _Optional[str] = ..., attempt: _Optional[int] = ..., status: _Optional[_Union[Result.Status, str]] = ..., error: _Optional[str] = ..., retry_delay_s: _Optional[float] = ..., payload: _Optional[bytes] = ..., duration_s: _Optional[float] = ..., next_kind: _Optional[str] = ..., next_max_jobs: _Optional[int] = ..., grant_token: _Optional[bytes] = ...) -> None: ...

class ResultAck(_message.Message):
    __slots__ = ("accepted", "duplicate", "reason", "next")
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    DUPLICATE_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    NEXT_FIELD_NUMBER: _ClassVar[int]
    accepted: bool
    duplicate: bool
    reason: str
    next: ClaimReply
    def __init__(self, accepted: _Optional[bool] = ..., duplicate: _Optional[bool] = ..., reason: _Optional[str] = ..., next: _Optional[_Union[ClaimReply, _Mapping]] = ...) -> None: ...

class ResultBatch(_message.Message):
    __slots__ = ("results",)
    RESULTS_FIELD_NUMBER: _ClassVar[int]
    results: _containers.RepeatedCompositeFieldContainer[Result]
    def __init__(self, results: _Optional[_Iterable[_Union[Result, _Mapping]]] = ...) -> None: ...

class ResultBatchAck(_message.Message):
    __slots__ = ("acks", "next")
    ACKS_FIELD_NUMBER: _ClassVar[int]
    NEXT_FIELD_NUMBER: _ClassVar[int]
    acks: _containers.RepeatedCompositeFieldContainer[ResultAck]
    next: ClaimReply
    def __init__(self, acks: _Optional[_Iterable[_Union[ResultAck, _Mapping]]] = ..., next: _Optional[_Union[ClaimReply, _Mapping]] = ...) -> None: ...

class SimulateJob(_message.Message):
    __slots__ = ("config_json", "scene_index", "references", "previous")
    CONFIG_JSON_FIELD_NUMBER: _ClassVar[int]
    SCENE_INDEX_FIELD_NUMBER: _ClassVar[int]
    REFERENCES_FIELD_NUMBER: _ClassVar[int]
    PREVIOUS_FIELD_NUMBER: _ClassVar[int]
    config_json: str
    scene_index: int
    references: _containers.RepeatedCompositeFieldContainer[ReferencePose]
    previous: SceneState
    def __init__(self, config_json: _Optional[str] = ..., scene_index: _Optional[int] = ..., references: _Optional[_Iterable[_Union[ReferencePose, _Mapping]]] = ..., previous: _Optional[_Union[SceneState, _Mapping]] = ...) -> None: ...

class ReferencePose(_message.Message):
    __slots__ = ("class_name", "T_cam_obj")
    CLASS_NAME_FIELD_NUMBER: _ClassVar[int]
    T_CAM_OBJ_FIELD_NUMBER: _ClassVar[int]
    class_name: str
    T_cam_obj: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, class_name: _Optional[str] = ..., T_cam_obj: _Optional[_Iterable[float]] = ...) -> None: ...

class ObjectPose(_message.Message):
    __slots__ = ("instance_id", "asset", "class_name", "class_id", "T_world_obj")
    INSTANCE_ID_FIELD_NUMBER: _ClassVar[int]
    ASSET_FIELD_NUMBER: _ClassVar[int]
    CLASS_NAME_FIELD_NUMBER: _ClassVar[int]
    CLASS_ID_FIELD_NUMBER: _ClassVar[int]
    T_WORLD_OBJ_FIELD_NUMBER: _ClassVar[int]
    instance_id: int
    asset: str
    class_name: str
    class_id: int
    T_world_obj: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, instance_id: _Optional[int] = ..., asset: _Optional[str] = ..., class_name: _Optional[str] = ..., class_id: _Optional[int] = ..., T_world_obj: _Optional[_Iterable[float]] = ...) -> None: ...

class DroppedObject(_message.Message):
    __slots__ = ("asset", "reason")
    ASSET_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    asset: str
    reason: str
    def __init__(self, asset: _Optional[str] = ..., reason: _Optional[str] = ...) -> None: ...

class SceneState(_message.Message):
    __slots__ = ("scene_index", "objects", "dropped", "settle_steps", "settled", "T_world_surface", "seed", "T_world_cams", "reference_matches", "solved_cameras", "moved_instance_id")
    SCENE_INDEX_FIELD_NUMBER: _ClassVar[int]
    OBJECTS_FIELD_NUMBER: _ClassVar[int]
    DROPPED_FIELD_NUMBER: _ClassVar[int]
    SETTLE_STEPS_FIELD_NUMBER: _ClassVar[int]
    SETTLED_FIELD_NUMBER: _ClassVar[int]
    T_WORLD_SURFACE_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    T_WORLD_CAMS_FIELD_NUMBER: _ClassVar[int]
    REFERENCE_MATCHES_FIELD_NUMBER: _ClassVar[int]
    SOLVED_CAMERAS_FIELD_NUMBER: _ClassVar[int]
    MOVED_INSTANCE_ID_FIELD_NUMBER: _ClassVar[int]
    scene_index: int
    objects: _containers.RepeatedCompositeFieldContainer[ObjectPose]
    dropped: _containers.RepeatedCompositeFieldContainer[DroppedObject]
    settle_steps: int
    settled: bool
    T_world_surface: _containers.RepeatedScalarFieldContainer[float]
    seed: int
    T_world_cams: _containers.RepeatedScalarFieldContainer[float]
    reference_matches: int
    solved_cameras: int
    moved_instance_id: int
    def __init__(self, scene_index: _Optional[int] = ..., objects: _Optional[_Iterable[_Union[ObjectPose, _Mapping]]] = ..., dropped: _Optional[_Iterable[_Union[DroppedObject, _Mapping]]] = ..., settle_steps: _Optional[int] = ..., settled: _Optional[bool] = ..., T_world_surface: _Optional[_Iterable[float]] = ..., seed: _Optional[int] = ..., T_world_cams: _Optional[_Iterable[float]] = ..., reference_matches: _Optional[int] = ..., solved_cameras: _Optional[int] = ..., moved_instance_id: _Optional[int] = ...) -> None: ...

class RenderJob(_message.Message):
    __slots__ = ("config_json", "scene", "mode")
    CONFIG_JSON_FIELD_NUMBER: _ClassVar[int]
    SCENE_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    config_json: str
    scene: SceneState
    mode: str
    def __init__(self, config_json: _Optional[str] = ..., scene: _Optional[_Union[SceneState, _Mapping]] = ..., mode: _Optional[str] = ...) -> None: ...

class Box2D(_message.Message):
    __slots__ = ("x1", "y1", "x2", "y2")
    X1_FIELD_NUMBER: _ClassVar[int]
    Y1_FIELD_NUMBER: _ClassVar[int]
    X2_FIELD_NUMBER: _ClassVar[int]
    Y2_FIELD_NUMBER: _ClassVar[int]
    x1: float
    y1: float
    x2: float
    y2: float
    def __init__(self, x1: _Optional[float] = ..., y1: _Optional[float] = ..., x2: _Optional[float] = ..., y2: _Optional[float] = ...) -> None: ...

class Lighting(_message.Message):
    __slots__ = ("direction", "color", "temperature_k", "intensity", "ambient", "diffuse", "specular")
    DIRECTION_FIELD_NUMBER: _ClassVar[int]
    COLOR_FIELD_NUMBER: _ClassVar[int]
    TEMPERATURE_K_FIELD_NUMBER: _ClassVar[int]
    INTENSITY_FIELD_NUMBER: _ClassVar[int]
    AMBIENT_FIELD_NUMBER: _ClassVar[int]
    DIFFUSE_FIELD_NUMBER: _ClassVar[int]
    SPECULAR_FIELD_NUMBER: _ClassVar[int]
    direction: _containers.RepeatedScalarFieldContainer[float]
    color: _containers.RepeatedScalarFieldContainer[float]
    temperature_k: float
    intensity: float
    ambient: float
    diffuse: float
    specular: float
    def __init__(self, direction: _Optional[_Iterable[float]] = ..., color: _Optional[_Iterable[float]] = ..., temperature_k: _Optional[float] = ..., intensity: _Optional[float] = ..., ambient: _Optional[float] = ..., diffuse: _Optional[float] = ..., specular: _Optional[float] = ...) -> None: ...

class ObjectLabel(_message.Message):
    __slots__ = ("instance_id", "class_name", "class_id", "amodal_box", "visible_box", "visib_fract", "px_count_visib", "px_count_all", "R_cam_obj", "t_cam_obj_mm", "low_visibility", "in_view", "amodal_box_unclipped", "px_count_full", "truncation", "visib_fract_full")
    INSTANCE_ID_FIELD_NUMBER: _ClassVar[int]
    CLASS_NAME_FIELD_NUMBER: _ClassVar[int]
    CLASS_ID_FIELD_NUMBER: _ClassVar[int]
    AMODAL_BOX_FIELD_NUMBER: _ClassVar[int]
    VISIBLE_BOX_FIELD_NUMBER: _ClassVar[int]
    VISIB_FRACT_FIELD_NUMBER: _ClassVar[int]
    PX_COUNT_VISIB_FIELD_NUMBER: _ClassVar[int]
    PX_COUNT_ALL_FIELD_NUMBER: _ClassVar[int]
    R_CAM_OBJ_FIELD_NUMBER: _ClassVar[int]
    T_CAM_OBJ_MM_FIELD_NUMBER: _ClassVar[int]
    LOW_VISIBILITY_FIELD_NUMBER: _ClassVar[int]
    IN_VIEW_FIELD_NUMBER: _ClassVar[int]
    AMODAL_BOX_UNCLIPPED_FIELD_NUMBER: _ClassVar[int]
    PX_COUNT_FULL_FIELD_NUMBER: _ClassVar[int]
    TRUNCATION_FIELD_NUMBER: _ClassVar[int]
    VISIB_FRACT_FULL_FIELD_NUMBER: _ClassVar[int]
    instance_id: int
    class_name: str
    class_id: int
    amodal_box: Box2D
    visible_box: Box2D
    visib_fract: float
    px_count_visib: int
    px_count_all: int
    R_cam_obj: _containers.RepeatedScalarFieldContainer[float]
    t_cam_obj_mm: _containers.RepeatedScalarFieldContainer[float]
    low_visibility: bool
    in_view: bool
    amodal_box_unclipped: Box2D
    px_count_full: int
    truncation: float
    visib_fract_full: float
    def __init__(self, instance_id: _Optional[int] = ..., class_name: _Optional[str] = ..., class_id: _Optional[int] = ..., amodal_box: _Optional[_Union[Box2D, _Mapping]] = ..., visible_box: _Optional[_Union[Box2D, _Mapping]] = ..., visib_fract: _Optional[float] = ..., px_count_visib: _Optional[int] = ..., px_count_all: _Optional[int] = ..., R_cam_obj: _Optional[_Iterable[float]] = ..., t_cam_obj_mm: _Optional[_Iterable[float]] = ..., low_visibility: _Optional[bool] = ..., in_view: _Optional[bool] = ..., amodal_box_unclipped: _Optional[_Union[Box2D, _Mapping]] = ..., px_count_full: _Optional[int] = ..., truncation: _Optional[float] = ..., visib_fract_full: _Optional[float] = ...) -> None: ...

class ViewLabels(_message.Message):
    __slots__ = ("scene_index", "view_index", "width", "height", "K", "T_world_cam", "objects", "lighting", "renderer", "source", "ignore")
    SCENE_INDEX_FIELD_NUMBER: _ClassVar[int]
    VIEW_INDEX_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    K_FIELD_NUMBER: _ClassVar[int]
    T_WORLD_CAM_FIELD_NUMBER: _ClassVar[int]
    OBJECTS_FIELD_NUMBER: _ClassVar[int]
    LIGHTING_FIELD_NUMBER: _ClassVar[int]
    RENDERER_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    IGNORE_FIELD_NUMBER: _ClassVar[int]
    scene_index: int
    view_index: int
    width: int
    height: int
    K: _containers.RepeatedScalarFieldContainer[float]
    T_world_cam: _containers.RepeatedScalarFieldContainer[float]
    objects: _containers.RepeatedCompositeFieldContainer[ObjectLabel]
    lighting: Lighting
    renderer: str
    source: str
    ignore: _containers.RepeatedCompositeFieldContainer[Box2D]
    def __init__(self, scene_index: _Optional[int] = ..., view_index: _Optional[int] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., K: _Optional[_Iterable[float]] = ..., T_world_cam: _Optional[_Iterable[float]] = ..., objects: _Optional[_Iterable[_Union[ObjectLabel, _Mapping]]] = ..., lighting: _Optional[_Union[Lighting, _Mapping]] = ..., renderer: _Optional[str] = ..., source: _Optional[str] = ..., ignore: _Optional[_Iterable[_Union[Box2D, _Mapping]]] = ...) -> None: ...

class ViewImages(_message.Message):
    __slots__ = ("view_index", "rgb_png", "depth_mm", "mask", "labels")
    VIEW_INDEX_FIELD_NUMBER: _ClassVar[int]
    RGB_PNG_FIELD_NUMBER: _ClassVar[int]
    DEPTH_MM_FIELD_NUMBER: _ClassVar[int]
    MASK_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    view_index: int
    rgb_png: bytes
    depth_mm: bytes
    mask: bytes
    labels: ViewLabels
    def __init__(self, view_index: _Optional[int] = ..., rgb_png: _Optional[bytes] = ..., depth_mm: _Optional[bytes] = ..., mask: _Optional[bytes] = ..., labels: _Optional[_Union[ViewLabels, _Mapping]] = ...) -> None: ...

class RenderOutput(_message.Message):
    __slots__ = ("scene_index", "views")
    SCENE_INDEX_FIELD_NUMBER: _ClassVar[int]
    VIEWS_FIELD_NUMBER: _ClassVar[int]
    scene_index: int
    views: _containers.RepeatedCompositeFieldContainer[ViewImages]
    def __init__(self, scene_index: _Optional[int] = ..., views: _Optional[_Iterable[_Union[ViewImages, _Mapping]]] = ...) -> None: ...

class StoredViews(_message.Message):
    __slots__ = ("views", "next_scene")
    VIEWS_FIELD_NUMBER: _ClassVar[int]
    NEXT_SCENE_FIELD_NUMBER: _ClassVar[int]
    views: _containers.RepeatedCompositeFieldContainer[ViewImages]
    next_scene: int
    def __init__(self, views: _Optional[_Iterable[_Union[ViewImages, _Mapping]]] = ..., next_scene: _Optional[int] = ...) -> None: ...

class Provenance(_message.Message):
    __slots__ = ("job_id", "kind", "index", "attempt", "worker_id", "seed", "duration_s")
    JOB_ID_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    INDEX_FIELD_NUMBER: _ClassVar[int]
    ATTEMPT_FIELD_NUMBER: _ClassVar[int]
    WORKER_ID_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    DURATION_S_FIELD_NUMBER: _ClassVar[int]
    job_id: str
    kind: str
    index: int
    attempt: int
    worker_id: str
    seed: int
    duration_s: float
    def __init__(self, job_id: _Optional[str] = ..., kind: _Optional[str] = ..., index: _Optional[int] = ..., attempt: _Optional[int] = ..., worker_id: _Optional[str] = ..., seed: _Optional[int] = ..., duration_s: _Optional[float] = ...) -> None: ...

class JobFailure(_message.Message):
    __slots__ = ("job_id", "kind", "index", "attempts", "error")
    JOB_ID_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    INDEX_FIELD_NUMBER: _ClassVar[int]
    ATTEMPTS_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    job_id: str
    kind: str
    index: int
    attempts: int
    error: str
    def __init__(self, job_id: _Optional[str] = ..., kind: _Optional[str] = ..., index: _Optional[int] = ..., attempts: _Optional[int] = ..., error: _Optional[str] = ...) -> None: ...

class TrainMetrics(_message.Message):
    __slots__ = ("step", "loss", "terms", "lr", "images_per_s", "eta_s")
    class TermsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    STEP_FIELD_NUMBER: _ClassVar[int]
    LOSS_FIELD_NUMBER: _ClassVar[int]
    TERMS_FIELD_NUMBER: _ClassVar[int]
    LR_FIELD_NUMBER: _ClassVar[int]
    IMAGES_PER_S_FIELD_NUMBER: _ClassVar[int]
    ETA_S_FIELD_NUMBER: _ClassVar[int]
    step: int
    loss: float
    terms: _containers.ScalarMap[str, float]
    lr: float
    images_per_s: float
    eta_s: float
    def __init__(self, step: _Optional[int] = ..., loss: _Optional[float] = ..., terms: _Optional[_Mapping[str, float]] = ..., lr: _Optional[float] = ..., images_per_s: _Optional[float] = ..., eta_s: _Optional[float] = ...) -> None: ...

class TrainJob(_message.Message):
    __slots__ = ("args_json", "runs", "selections", "evaluate_run")
    ARGS_JSON_FIELD_NUMBER: _ClassVar[int]
    RUNS_FIELD_NUMBER: _ClassVar[int]
    SELECTIONS_FIELD_NUMBER: _ClassVar[int]
    EVALUATE_RUN_FIELD_NUMBER: _ClassVar[int]
    args_json: str
    runs: _containers.RepeatedScalarFieldContainer[str]
    selections: _containers.RepeatedCompositeFieldContainer[RunSelection]
    evaluate_run: str
    def __init__(self, args_json: _Optional[str] = ..., runs: _Optional[_Iterable[str]] = ..., selections: _Optional[_Iterable[_Union[RunSelection, _Mapping]]] = ..., evaluate_run: _Optional[str] = ...) -> None: ...

class RunSelection(_message.Message):
    __slots__ = ("run", "scenes")
    RUN_FIELD_NUMBER: _ClassVar[int]
    SCENES_FIELD_NUMBER: _ClassVar[int]
    run: str
    scenes: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, run: _Optional[str] = ..., scenes: _Optional[_Iterable[int]] = ...) -> None: ...

class RoundReport(_message.Message):
    __slots__ = ("round", "summary_json")
    ROUND_FIELD_NUMBER: _ClassVar[int]
    SUMMARY_JSON_FIELD_NUMBER: _ClassVar[int]
    round: int
    summary_json: str
    def __init__(self, round: _Optional[int] = ..., summary_json: _Optional[str] = ...) -> None: ...

class TrainResult(_message.Message):
    __slots__ = ("checkpoint", "summary_json", "metrics")
    CHECKPOINT_FIELD_NUMBER: _ClassVar[int]
    SUMMARY_JSON_FIELD_NUMBER: _ClassVar[int]
    METRICS_FIELD_NUMBER: _ClassVar[int]
    checkpoint: bytes
    summary_json: str
    metrics: _containers.RepeatedCompositeFieldContainer[TrainMetrics]
    def __init__(self, checkpoint: _Optional[bytes] = ..., summary_json: _Optional[str] = ..., metrics: _Optional[_Iterable[_Union[TrainMetrics, _Mapping]]] = ...) -> None: ...

class RegisterJob(_message.Message):
    __slots__ = ("capture_run", "scene_index", "view_indices", "boxes", "model_run", "params_json", "config_json")
    CAPTURE_RUN_FIELD_NUMBER: _ClassVar[int]
    SCENE_INDEX_FIELD_NUMBER: _ClassVar[int]
    VIEW_INDICES_FIELD_NUMBER: _ClassVar[int]
    BOXES_FIELD_NUMBER: _ClassVar[int]
    MODEL_RUN_FIELD_NUMBER: _ClassVar[int]
    PARAMS_JSON_FIELD_NUMBER: _ClassVar[int]
    CONFIG_JSON_FIELD_NUMBER: _ClassVar[int]
    capture_run: str
    scene_index: int
    view_indices: _containers.RepeatedScalarFieldContainer[int]
    boxes: str
    model_run: str
    params_json: str
    config_json: str
    def __init__(self, capture_run: _Optional[str] = ..., scene_index: _Optional[int] = ..., view_indices: _Optional[_Iterable[int]] = ..., boxes: _Optional[str] = ..., model_run: _Optional[str] = ..., params_json: _Optional[str] = ..., config_json: _Optional[str] = ...) -> None: ...

class RegisteredObject(_message.Message):
    __slots__ = ("class_name", "class_id", "accepted", "reason", "T_world_obj", "lcp", "rmse_m", "box_agreement", "depth_violation", "views_with_box", "cloud_points", "seconds", "cloud_xyz", "surface_agreement", "segment_points", "box_inside", "instance", "segment_inside", "segment_inside_carved", "wall_share")
    CLASS_NAME_FIELD_NUMBER: _ClassVar[int]
    CLASS_ID_FIELD_NUMBER: _ClassVar[int]
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    T_WORLD_OBJ_FIELD_NUMBER: _ClassVar[int]
    LCP_FIELD_NUMBER: _ClassVar[int]
    RMSE_M_FIELD_NUMBER: _ClassVar[int]
    BOX_AGREEMENT_FIELD_NUMBER: _ClassVar[int]
    DEPTH_VIOLATION_FIELD_NUMBER: _ClassVar[int]
    VIEWS_WITH_BOX_FIELD_NUMBER: _ClassVar[int]
    CLOUD_POINTS_FIELD_NUMBER: _ClassVar[int]
    SECONDS_FIELD_NUMBER: _ClassVar[int]
    CLOUD_XYZ_FIELD_NUMBER: _ClassVar[int]
    SURFACE_AGREEMENT_FIELD_NUMBER: _ClassVar[int]
    SEGMENT_POINTS_FIELD_NUMBER: _ClassVar[int]
    BOX_INSIDE_FIELD_NUMBER: _ClassVar[int]
    INSTANCE_FIELD_NUMBER: _ClassVar[int]
    SEGMENT_INSIDE_FIELD_NUMBER: _ClassVar[int]
    SEGMENT_INSIDE_CARVED_FIELD_NUMBER: _ClassVar[int]
    WALL_SHARE_FIELD_NUMBER: _ClassVar[int]
    class_name: str
    class_id: int
    accepted: bool
    reason: str
    T_world_obj: _containers.RepeatedScalarFieldContainer[float]
    lcp: float
    rmse_m: float
    box_agreement: float
    depth_violation: float
    views_with_box: int
    cloud_points: int
    seconds: float
    cloud_xyz: bytes
    surface_agreement: float
    segment_points: int
    box_inside: float
    instance: int
    segment_inside: float
    segment_inside_carved: float
    wall_share: float
    def __init__(self, class_name: _Optional[str] = ..., class_id: _Optional[int] = ..., accepted: _Optional[bool] = ..., reason: _Optional[str] = ..., T_world_obj: _Optional[_Iterable[float]] = ..., lcp: _Optional[float] = ..., rmse_m: _Optional[float] = ..., box_agreement: _Optional[float] = ..., depth_violation: _Optional[float] = ..., views_with_box: _Optional[int] = ..., cloud_points: _Optional[int] = ..., seconds: _Optional[float] = ..., cloud_xyz: _Optional[bytes] = ..., surface_agreement: _Optional[float] = ..., segment_points: _Optional[int] = ..., box_inside: _Optional[float] = ..., instance: _Optional[int] = ..., segment_inside: _Optional[float] = ..., segment_inside_carved: _Optional[float] = ..., wall_share: _Optional[float] = ...) -> None: ...

class Detection2D(_message.Message):
    __slots__ = ("view_index", "class_name", "box", "score")
    VIEW_INDEX_FIELD_NUMBER: _ClassVar[int]
    CLASS_NAME_FIELD_NUMBER: _ClassVar[int]
    BOX_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    view_index: int
    class_name: str
    box: Box2D
    score: float
    def __init__(self, view_index: _Optional[int] = ..., class_name: _Optional[str] = ..., box: _Optional[_Union[Box2D, _Mapping]] = ..., score: _Optional[float] = ...) -> None: ...

class RegisterOutput(_message.Message):
    __slots__ = ("scene_index", "method", "objects", "views", "boxes")
    SCENE_INDEX_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    OBJECTS_FIELD_NUMBER: _ClassVar[int]
    VIEWS_FIELD_NUMBER: _ClassVar[int]
    BOXES_FIELD_NUMBER: _ClassVar[int]
    scene_index: int
    method: str
    objects: _containers.RepeatedCompositeFieldContainer[RegisteredObject]
    views: _containers.RepeatedCompositeFieldContainer[ViewImages]
    boxes: _containers.RepeatedCompositeFieldContainer[Detection2D]
    def __init__(self, scene_index: _Optional[int] = ..., method: _Optional[str] = ..., objects: _Optional[_Iterable[_Union[RegisteredObject, _Mapping]]] = ..., views: _Optional[_Iterable[_Union[ViewImages, _Mapping]]] = ..., boxes: _Optional[_Iterable[_Union[Detection2D, _Mapping]]] = ...) -> None: ...
