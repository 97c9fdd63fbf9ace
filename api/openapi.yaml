openapi: 3.0.3
info:
  title: CKM localisation service (ckm serve)
  version: 0.1.0
  description: |
    Calibrate a biplane cubic-phase-mask microscope from a bead z-stack, localise uploaded movies as
    background jobs, localise frames live as they arrive (sessions), and compute depth maps of extended
    scenes from one biplane frame (depthmaps). Units follow [docs/conventions.md](../docs/conventions.md):
    nanometres on the object side, photons = photoelectrons; frames are 1-based in CSV and 0-based in
    JSON / NDJSON. A guide with examples: [docs/api.md](../docs/api.md).

    Ids are server-generated UUIDs, accepted only in canonical form (36 characters, lower-case hex and
    hyphens); any other path id or calibration_id gets 400. Every error is
    `application/problem+json` (schema `Problem`). With `--token-file`, every route except `/healthz` needs
    `Authorization: Bearer <token>` (401 otherwise). Work left `queued` or `running` when the server stopped
    is marked `failed` with error `interrupted` at the next start.

    Timeouts (`--request-timeout-s`, default 60): a request body may not stall for longer (408); requests
    other than the uploads (POST /v1/calibrations, /v1/calibrations:import, /v1/jobs, /v1/depthmaps,
    /v1/sessions/{id}/frames) must reach their response head within it (408 otherwise, e.g. a plot or
    render waiting for a busy worker). Streamed table downloads are not cut. A connection that does not send
    a complete request head within the same time, or idles that long between requests, is closed.

    Browser checks (any route, before authentication; docs/api.md#security): a Host header that is not
    localhost, a loopback or listening address or a name given with --allowed-host gets 403 (DNS
    rebinding); a request other than GET/HEAD/OPTIONS whose Origin is neither the server's own nor one given
    with --cors-origin gets 403 (cross-site request forgery). Replies to an allowed origin carry
    Access-Control-Allow-Origin; its preflight OPTIONS requests are answered 204.

    Resource bounds: what one request decodes (a calibration stack, a session batch, an unpacked import) is
    at most --max-decoded-mb (413); every TIFF page's declared size is checked before it is decoded. Open
    sessions (--max-sessions), session batches in flight (--max-session-uploads) and queued work
    (--max-queued, admitted atomically) beyond their bounds get 429 with Retry-After. A full disk gives 507.
servers:
  - url: http://127.0.0.1:8571
security:
  - bearer: []
paths:
  /healthz:
    get:
      summary: Liveness (never needs a token; answers while all workers are busy)
      security: []
      responses:
        '200':
          description: ready
          content:
            application/json:
              schema: {type: object, properties: {status: {type: string, enum: [ok]}}}
  /metrics:
    get:
      summary: Prometheus metrics (items by kind and state, frames processed, localisations, queue depth, busy workers)
      responses:
        '200':
          description: Prometheus text exposition format 0.0.4
          content:
            text/plain: {schema: {type: string}}
        '401': {$ref: '#/components/responses/Problem'}
  /v1/calibrations:
    get:
      summary: List calibrations, newest first
      responses:
        '200':
          description: all calibrations
          content:
            application/json:
              schema:
                type: object
                properties:
                  calibrations: {type: array, items: {$ref: '#/components/schemas/Calibration'}}
        '401': {$ref: '#/components/responses/Problem'}
    post:
      summary: Calibrate from a through-focus bead stack (runs asynchronously, with the defaults of ckm calibrate)
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              type: object
              required: [stack, z_start_nm, z_step_nm]
              properties:
                stack: {type: string, format: binary, description: 'multi-page TIFF (u8/u16/i16/u32/f32), both channels per frame, ≥ 5 planes'}
                setup: {type: string, description: 'setup.json text (docs/setup.md); default the built-in thesis instrument'}
                z_start_nm: {type: number, description: depth of the bead layer in the first frame (nm), finite}
                z_step_nm: {type: number, description: depth step between frames (nm), finite, non-zero}
      responses:
        '202':
          description: accepted
          content:
            application/json:
              schema:
                type: object
                properties:
                  id: {type: string, format: uuid}
                  state: {type: string, enum: [queued]}
                  status_url: {type: string}
        '400': {$ref: '#/components/responses/Problem'}
        '401': {$ref: '#/components/responses/Problem'}
        '413': {$ref: '#/components/responses/Problem'}
        '415': {$ref: '#/components/responses/Problem'}
        '422': {$ref: '#/components/responses/Problem'}
        '429': {$ref: '#/components/responses/TooMany'}
  '/v1/calibrations:import':
    post:
      summary: Import an existing profile directory (calib/README.md) as a done calibration
      description: |
        The profile's seven files (profile.json, psf_focus_1.tif, psf_focus_2.tif, psf_stack_1.tif,
        psf_stack_2.tif, plane_maps.json, fiducials.csv), each exactly once and nothing else, either as a tar
        archive (optionally gzip-compressed; files at the top level or in one top-level directory) or as
        multipart file fields named by their file names. Tar entries that are not regular files (symlinks,
        links, devices), absolute paths, '..' components, deeper nesting, unknown or repeated names → 422;
        an entry or a total unpacked size above --max-upload-mb → 413. The profile is validated in a
        temporary directory (schema, PSF sizes, plane counts, channel maps, a localiser is built,
        fiducials.csv parsed) and only then moved into place. The optional psf_spline_1.tif, psf_spline_2.tif
        and psf_spline.json of a profile written by ckm calibrate are not accepted: leave them out (the spline
        PSF is rebuilt from the stacks on load).
      parameters:
        - {name: name, in: query, schema: {type: string, maxLength: 200}, description: 'display name (source_name); default "import"'}
      requestBody:
        required: true
        content:
          application/x-tar: {schema: {type: string, format: binary}}
          application/gzip: {schema: {type: string, format: binary, description: gzip-compressed tar}}
          multipart/form-data:
            schema:
              type: object
              description: one file field per profile file; the part's filename (else its field name) is the profile file name
              additionalProperties: {type: string, format: binary}
      responses:
        '201':
          description: imported
          content:
            application/json:
              schema:
                type: object
                properties:
                  id: {type: string, format: uuid}
                  state: {type: string, enum: [done]}
                  status_url: {type: string}
                  summary: {type: object, description: CalibrationSummary}
        '400': {$ref: '#/components/responses/Problem'}
        '401': {$ref: '#/components/responses/Problem'}
        '408': {$ref: '#/components/responses/Problem'}
        '413': {$ref: '#/components/responses/Problem'}
        '415': {$ref: '#/components/responses/Problem'}
        '422': {$ref: '#/components/responses/Problem'}
        '507': {$ref: '#/components/responses/Problem'}
  /v1/calibrations/{id}:
    parameters:
      - {$ref: '#/components/parameters/Id'}
    get:
      summary: State of a calibration; its summary when done
      responses:
        '200':
          description: the calibration
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Calibration'}
        '400': {$ref: '#/components/responses/Problem'}
        '404': {$ref: '#/components/responses/Problem'}
    delete:
      summary: Delete a finished (done or failed) calibration and its profile (409 while it runs, or while queued or running jobs or depth maps use it)
      responses:
        '204': {description: deleted}
        '400': {$ref: '#/components/responses/Problem'}
        '404': {$ref: '#/components/responses/Problem'}
        '409': {$ref: '#/components/responses/Problem'}
  /v1/calibrations/{id}/plots/{file}:
    parameters:
      - {$ref: '#/components/parameters/Id'}
      - name: file
        in: path
        required: true
        description: 'the figure (as drawn by ckm calibration plots); any other name → 404'
        schema: {type: string, enum: [disparity_vs_z.png, z_residuals.png, lateral_shift.png, widths_vs_z.png, psf_focus.png, map_residuals.png, map_error.png]}
    get:
      summary: Diagnostic figure of a done calibration (rendered on a worker once, then cached in the profile)
      responses:
        '200':
          description: PNG (900 × 600 px line plots; psf_focus is the two in-focus PSFs, log grey)
          content:
            image/png: {schema: {type: string, format: binary}}
        '400': {$ref: '#/components/responses/Problem'}
        '404': {$ref: '#/components/responses/Problem'}
        '408': {$ref: '#/components/responses/Problem'}
        '409': {$ref: '#/components/responses/Problem'}
  /v1/jobs:
    get:
      summary: List jobs, newest first
      responses:
        '200':
          description: all jobs
          content:
            application/json:
              schema:
                type: object
                properties:
                  jobs: {type: array, items: {$ref: '#/components/schemas/Job'}}
    post:
      summary: Localise a movie with a calibration (the upload is streamed to disk; runs asynchronously; options not listed take the defaults of ckm localize)
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              type: object
              required: [frames, calibration_id]
              properties:
                frames: {type: string, format: binary, description: multi-page TIFF of camera frames (ADU)}
                calibration_id: {type: string, format: uuid, description: a calibration in state done}
                z_relative_to_focus: {type: boolean, default: false, description: report z relative to the calibrated nominal focus}
                threshold_sigma: {type: number, description: 'detection threshold (robust sigma), finite, > 0; default 6 (gaussian) or 5 (spline-mle)'}
                joint_detection: {type: boolean, description: 'also detect emitters from both channels'' evidence summed along the disparity segment (finds faint emitters below the per-channel threshold); default false (gaussian) or true (spline-mle)'}
                residual_detection: {type: boolean, description: 'spline-mle with joint detection: subtract each frame''s fitted emitters and search the residual jointly on a near-matched filter instead of the deconvolved detection images (finds fainter emitters; false is about 1.1x faster); default true (spline-mle)'}
                pair_max_px: {type: number, default: 1.5, description: 'largest distance (px) from the disparity segment, finite, > 0'}
                lateral: {type: string, enum: [weighted, average, reference], default: weighted}
                method: {type: string, enum: [gaussian, spline-mle], default: gaussian, description: 'gaussian (thesis pipeline) or spline-mle (joint biplane Poisson MLE with the calibrated spline PSFs; status 7 = goodness-of-fit flag (deviance or PSF scale), 8 = MLE failed)'}
                frame_range: {type: string, example: '1:500', description: 'frames to process, 1-based inclusive A:B (either side may be empty)'}
      responses:
        '202':
          description: accepted
          content:
            application/json:
              schema:
                type: object
                properties:
                  id: {type: string, format: uuid}
                  state: {type: string, enum: [queued]}
                  frames_total: {type: integer}
                  status_url: {type: string}
        '400': {$ref: '#/components/responses/Problem'}
        '404': {$ref: '#/components/responses/Problem'}
        '409': {$ref: '#/components/responses/Problem'}
        '413': {$ref: '#/components/responses/Problem'}
        '415': {$ref: '#/components/responses/Problem'}
        '422': {$ref: '#/components/responses/Problem'}
        '429': {$ref: '#/components/responses/TooMany'}
  /v1/jobs/{id}:
    parameters:
      - {$ref: '#/components/parameters/Id'}
    get:
      summary: State and progress of a job
      responses:
        '200':
          description: the job
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Job'}
        '400': {$ref: '#/components/responses/Problem'}
        '404': {$ref: '#/components/responses/Problem'}
    delete:
      summary: Cancel a queued or running job (202), or delete a finished one and its result (204)
      responses:
        '202': {description: cancellation requested}
        '204': {description: deleted}
        '400': {$ref: '#/components/responses/Problem'}
        '404': {$ref: '#/components/responses/Problem'}
  /v1/jobs/{id}/localizations:
    parameters:
      - {$ref: '#/components/parameters/Id'}
      - name: format
        in: query
        schema: {type: string, enum: [csv, json, ndjson], default: csv}
      - name: frames
        in: query
        description: 1-based inclusive frame range A:B
        schema: {type: string, example: '1:100'}
    get:
      summary: The localisation table of a done job, streamed from its result file
      responses:
        '200':
          description: the table (columns in schema Localization)
          content:
            text/csv: {schema: {type: string, description: 'ThunderSTORM CSV, header "id","frame","x [nm]",…; frame 1-based'}}
            application/json: {schema: {$ref: '#/components/schemas/LocTable'}}
            application/x-ndjson: {schema: {$ref: '#/components/schemas/Localization'}}
        '400': {$ref: '#/components/responses/Problem'}
        '404': {$ref: '#/components/responses/Problem'}
        '409': {$ref: '#/components/responses/Problem'}
  /v1/jobs/{id}/render.png:
    parameters:
      - {$ref: '#/components/parameters/Id'}
      - {name: pixel_nm, in: query, schema: {type: number, default: 10}, description: output pixel size (nm)}
      - {name: z_min_nm, in: query, schema: {type: number}, description: low end of the depth colormap (nm)}
      - {name: z_max_nm, in: query, schema: {type: number}, description: high end of the depth colormap (nm)}
    get:
      summary: Super-resolution image of a done job, coloured by z
      responses:
        '200':
          description: PNG
          content:
            image/png: {schema: {type: string, format: binary}}
        '400': {$ref: '#/components/responses/Problem'}
        '404': {$ref: '#/components/responses/Problem'}
        '409': {$ref: '#/components/responses/Problem'}
        '422': {$ref: '#/components/responses/Problem'}
  /v1/jobs/{id}/drift:
    parameters:
      - {$ref: '#/components/parameters/Id'}
      - name: format
        in: query
        schema: {type: string, enum: [csv, json, ndjson], default: csv}
    post:
      summary: A done job's table drift-corrected in 3D (as `ckm drift`), answered as a new table
      description: >-
        Same rows in the same order with x, y, z = measured − drift(frame). The JSON table's
        `metadata.drift` holds the report (method, `precision_nm` per axis from split halves, what was chosen
        from the data, warnings) and `trajectory_nm` (`dx`, `dy`, `dz`: one value per frame, frame 1 first,
        relative to frame 1). The job's own result is not changed. Runs on a worker.
      requestBody:
        required: false
        content:
          application/json:
            schema:
              type: object
              additionalProperties: false
              properties:
                method: {type: string, enum: [auto, rcc, fiducial], default: auto}
                segment_frames: {type: integer, minimum: 1, description: 'lateral segment length (frames) instead of the one chosen from the data (auto only)'}
                max_shift_nm: {type: number, default: 1000, description: largest drift between two coarse segments searched (nm)}
                max_precision_xy_nm: {type: number, default: 10, description: a worse lateral drift precision (nm) is a 422, not a correction}
                max_precision_z_nm: {type: number, default: 40, description: a worse axial drift precision (nm) is a 422}
                fiducial_min_presence: {type: number, default: 0.5, description: 'fiducial method: fraction of the frames an emitter must be present in'}
                fiducial_max_distance_nm: {type: number, default: 200, description: 'fiducial method: largest lateral step of one fiducial (nm)'}
      responses:
        '200':
          description: the corrected table (columns in schema Localization)
          content:
            text/csv: {schema: {type: string}}
            application/json: {schema: {$ref: '#/components/schemas/LocTable'}}
            application/x-ndjson: {schema: {$ref: '#/components/schemas/Localization'}}
        '400': {$ref: '#/components/responses/Problem'}
        '404': {$ref: '#/components/responses/Problem'}
        '409': {$ref: '#/components/responses/Problem'}
        '415': {$ref: '#/components/responses/Problem'}
        '422': {$ref: '#/components/responses/Problem'}
  /v1/jobs/{id}/merge:
    parameters:
      - {$ref: '#/components/parameters/Id'}
      - name: format
        in: query
        schema: {type: string, enum: [csv, json, ndjson], default: csv}
    post:
      summary: A done job's table with the localisations of each blinking event merged (as `ckm merge`)
      description: >-
        One row per event: precision-weighted mean x, y, z, summed photons, first frame, reduced
        uncertainties, plus columns `n_frames` (event length in frames) and `n_locs`. The JSON table's
        `metadata.merge` holds the report. Meant for drift-corrected tables. Runs on a worker.
      requestBody:
        required: false
        content:
          application/json:
            schema:
              type: object
              additionalProperties: false
              properties:
                max_distance_nm: {type: number, description: 'lateral linking distance (nm); absent = a 99.9 % χ² gate from the uncertainty columns'}
                max_gap_frames: {type: integer, minimum: 0, default: 1, description: dark frames allowed inside one event}
      responses:
        '200':
          description: the merged table
          content:
            text/csv: {schema: {type: string}}
            application/json: {schema: {$ref: '#/components/schemas/LocTable'}}
            application/x-ndjson: {schema: {$ref: '#/components/schemas/Localization'}}
        '400': {$ref: '#/components/responses/Problem'}
        '404': {$ref: '#/components/responses/Problem'}
        '409': {$ref: '#/components/responses/Problem'}
        '415': {$ref: '#/components/responses/Problem'}
        '422': {$ref: '#/components/responses/Problem'}
  /v1/sessions:
    post:
      summary: Open a live session
      requestBody:
        required: true
        content:
          application/json:
            schema:
              type: object
              required: [calibration_id]
              additionalProperties: false
              properties:
                calibration_id: {type: string, format: uuid}
                options:
                  type: object
                  additionalProperties: false
                  properties:
                    z_relative_to_focus: {type: boolean}
                    threshold_sigma: {type: number}
                    joint_detection: {type: boolean, description: 'default false (gaussian) or true (spline-mle)'}
                    residual_detection: {type: boolean, description: 'default true (spline-mle); ignored by gaussian'}
                    pair_max_px: {type: number}
                    lateral: {type: string, enum: [weighted, average, reference]}
                    method: {type: string, enum: [gaussian, spline-mle]}
      responses:
        '201':
          description: opened
          content:
            application/json:
              schema:
                type: object
                properties:
                  id: {type: string, format: uuid}
                  state: {type: string, enum: [open]}
                  frame_width: {type: integer, description: px}
                  frame_height: {type: integer, description: px}
                  frames_url: {type: string}
        '400': {$ref: '#/components/responses/Problem'}
        '404': {$ref: '#/components/responses/Problem'}
        '409': {$ref: '#/components/responses/Problem'}
        '415': {$ref: '#/components/responses/Problem'}
        '422': {$ref: '#/components/responses/Problem'}
        '429': {$ref: '#/components/responses/TooMany'}
  /v1/sessions/{id}:
    parameters:
      - {$ref: '#/components/parameters/Id'}
    get:
      summary: State of a session
      responses:
        '200':
          description: the session
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Session'}
        '400': {$ref: '#/components/responses/Problem'}
        '404': {$ref: '#/components/responses/Problem'}
    delete:
      summary: Close a session; its table becomes the result of a new job (kind session)
      responses:
        '200':
          description: closed
          content:
            application/json:
              schema:
                type: object
                properties:
                  id: {type: string, format: uuid}
                  state: {type: string, enum: [closed]}
                  job_id: {type: string, format: uuid}
                  frames: {type: integer}
                  localizations: {type: integer}
                  localizations_url: {type: string}
        '400': {$ref: '#/components/responses/Problem'}
        '404': {$ref: '#/components/responses/Problem'}
        '409': {$ref: '#/components/responses/Problem'}
  /v1/sessions/{id}/frames:
    parameters:
      - {$ref: '#/components/parameters/Id'}
      - {name: width, in: query, schema: {type: integer}, description: raw frames only - frame width (px)}
      - {name: height, in: query, schema: {type: integer}, description: raw frames only - frame height (px)}
      - {name: count, in: query, schema: {type: integer}, description: raw frames only - number of frames (checked against the body length)}
    post:
      summary: Localise a batch of frames; frame numbers continue across batches
      requestBody:
        required: true
        content:
          image/tiff: {schema: {type: string, format: binary}}
          application/octet-stream:
            schema: {type: string, format: binary, description: 'count × height × width little-endian u16 (ADU), row-major'}
      responses:
        '200':
          description: the batch's localisations (JSON table; NDJSON with Accept application/x-ndjson)
          content:
            application/json: {schema: {$ref: '#/components/schemas/LocTable'}}
            application/x-ndjson: {schema: {$ref: '#/components/schemas/Localization'}}
        '400': {$ref: '#/components/responses/Problem'}
        '404': {$ref: '#/components/responses/Problem'}
        '409': {$ref: '#/components/responses/Problem'}
        '413': {$ref: '#/components/responses/Problem'}
        '415': {$ref: '#/components/responses/Problem'}
        '422': {$ref: '#/components/responses/Problem'}
        '429': {$ref: '#/components/responses/TooMany'}
  /v1/sessions/{id}/localizations:
    parameters:
      - {$ref: '#/components/parameters/Id'}
      - {name: since_frame, in: query, schema: {type: integer, default: 0}, description: 0-based first frame to return}
      - {name: format, in: query, schema: {type: string, enum: [json, csv, ndjson], default: json}}
    get:
      summary: Localisations of an open session so far
      responses:
        '200':
          description: the table
          content:
            application/json: {schema: {$ref: '#/components/schemas/LocTable'}}
            text/csv: {schema: {type: string}}
            application/x-ndjson: {schema: {$ref: '#/components/schemas/Localization'}}
        '400': {$ref: '#/components/responses/Problem'}
        '404': {$ref: '#/components/responses/Problem'}
        '409': {$ref: '#/components/responses/Problem'}
  /v1/depthmaps:
    post:
      summary: Depth map, extended-depth-of-field intensity and confidence of one biplane frame (as ckm depthmap; runs asynchronously)
      description: |
        The frame is decoded with the server's read limits and checked against the calibration (frame size,
        sweep range, parameters) before the request is queued. Outputs are those of `ckm depthmap`, byte for
        byte: depth.tif (32-bit float, nm, calibration z), intensity.tif (32-bit float, photons),
        confidence.tif (32-bit float, 0…1), all per pixel of the first channel's region; preview.png; summary.json.
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              type: object
              required: [frame, calibration_id]
              properties:
                frame: {type: string, format: binary, description: 'TIFF with one biplane camera frame (ADU, full frame as calibrated; 16-bit or 32-bit float)'}
                calibration_id: {type: string, format: uuid, description: a calibration in state done with PSF stacks and plane maps}
                page: {type: integer, default: 1, description: 'page of the TIFF to use (1-based)'}
                z_min_nm: {type: number, description: 'first sweep depth (nm, calibration z); default the first usable calibration plane'}
                z_max_nm: {type: number, description: 'last sweep depth (nm); default the last usable plane'}
                z_step_nm: {type: number, description: 'sweep step (nm, > 0, 3…4096 depths); default the plane spacing'}
                sigma_px: {type: number, default: 6.0, description: 'σ of the Gaussian cost aggregation (px, 0.3…64)'}
                nsr: {type: string, default: 'auto', description: 'Wiener NSR - a number ≥ 0, auto (depth-dependent, from the calibrated PSFs and the frame noise), or auto*C (C > 0)'}
                guided_radius_px: {type: integer, default: 0, description: 'confidence-weighted guided-filter radius (px, ≤ 256); 0 = off'}
                guided_eps: {type: number, default: 0.01, description: 'guided-filter ε (> 0; used when guided_radius_px > 0)'}
                response_correction: {type: boolean, default: false, description: 'correct the depth scale by the matcher response to synthetic planes rendered with the calibration PSFs (slower)'}
                adaptive_smoothing: {type: boolean, default: true, description: 'noise-adaptive smoothing of the depth map (depth-guided filter with each pixel''s predicted depth noise as ε); false = raw per-pixel depths'}
                aligned_sigma_px: {type: number, minimum: 0, maximum: 64, default: 10, description: 'σ (px) of the prior-aligned second aggregation pass (each neighbour''s cost re-aggregated at its own first-pass depth); 0 = off'}
                intensity: {type: string, enum: [fused, in-focus], default: fused, description: 'intensity composition: two-channel Wiener fusion at each pixel''s depth, or the nearer-focus channel (thesis Eq. 2.84)'}
      responses:
        '202':
          description: accepted
          content:
            application/json:
              schema:
                type: object
                properties:
                  id: {type: string, format: uuid}
                  state: {type: string, enum: [queued]}
                  status_url: {type: string}
        '400': {$ref: '#/components/responses/Problem'}
        '404': {$ref: '#/components/responses/Problem'}
        '409': {$ref: '#/components/responses/Problem'}
        '413': {$ref: '#/components/responses/Problem'}
        '415': {$ref: '#/components/responses/Problem'}
        '422': {$ref: '#/components/responses/Problem'}
        '429': {$ref: '#/components/responses/TooMany'}
  /v1/depthmaps/{id}:
    parameters:
      - {$ref: '#/components/parameters/Id'}
    get:
      summary: State of a depth map, its options, and its summary and file URLs when done
      responses:
        '200':
          description: the depth map
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Depthmap'}
        '400': {$ref: '#/components/responses/Problem'}
        '404': {$ref: '#/components/responses/Problem'}
    delete:
      summary: Delete a finished (done or failed) depth map and its files
      responses:
        '204': {description: deleted}
        '400': {$ref: '#/components/responses/Problem'}
        '404': {$ref: '#/components/responses/Problem'}
        '409': {$ref: '#/components/responses/Problem'}
  /v1/depthmaps/{id}/{file}:
    parameters:
      - {$ref: '#/components/parameters/Id'}
      - name: file
        in: path
        required: true
        schema: {type: string, enum: [depth.tif, intensity.tif, confidence.tif, preview.png, summary.json]}
    get:
      summary: One output file of a done depth map (the bytes ckm depthmap writes)
      responses:
        '200':
          description: the file
          content:
            image/tiff: {schema: {type: string, format: binary, description: 'one page, 32-bit float, rows = y, cols = x'}}
            image/png: {schema: {type: string, format: binary}}
            application/json: {schema: {type: object, description: 'summary.json (schema ckm-depthmap/1)'}}
        '400': {$ref: '#/components/responses/Problem'}
        '404': {$ref: '#/components/responses/Problem'}
        '409': {$ref: '#/components/responses/Problem'}
  /v1/design:
    post:
      summary: Instrument design - the CRLB over a grid of cubic-mask strengths × biplane plane separations (as ckm design --json)
      description: |
        For every (alpha, separation) design: channel focal planes at -separation/2 and +separation/2 about the
        nominal focus, photons split 50/50, the rest of the instrument from `setup` (default the built-in
        instrument). Answered synchronously (the sweep runs on a worker thread behind the worker semaphore)
        with the document `ckm design --json` prints. At most 400 designs and 2001 depths per request.
      requestBody:
        required: true
        content:
          application/json:
            schema:
              type: object
              additionalProperties: false
              properties:
                setup: {type: object, description: 'an inline setup.json object (docs/setup.md); default the built-in thesis instrument'}
                alpha_waves: {type: array, items: {type: number, minimum: 0}, default: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10], description: 'cubic mask strengths (waves at the pupil edge)'}
                separation_nm: {type: array, items: {type: number, minimum: 0}, description: 'distances between the two channel focal planes (nm); default 0, 1000, ..., 19000'}
                z_min_nm: {type: number, default: -10000}
                z_max_nm: {type: number, default: 10000}
                z_step_nm: {type: number, default: 500}
                photons: {type: number, default: 4000, description: 'signal photons, total over both channels'}
                background: {type: number, default: 5, description: 'background photons per pixel, per channel'}
                aperture: {type: string, enum: [clear, shifted], default: clear}
                aperture_shift: {type: number, default: 0.52, description: 'aperture decentre (pupil radii), for aperture shifted'}
                aperture_shift_angle_deg: {type: number, default: 45, description: 'direction of the decentre in the mask axes (degrees)'}
                sigma_z_limit_nm: {type: number, default: 150, description: 'largest σz (nm) of a usable depth'}
                roi_px: {type: integer, nullable: true, description: 'window side (px) on the main lobe; null = the infinite-plane bound'}
                poisson_only: {type: boolean, default: false, description: 'shot noise only (else the setup camera read noise and ADU rounding)'}
      responses:
        '200':
          description: the sweep
          content:
            application/json:
              schema: {$ref: '#/components/schemas/Design'}
        '400': {$ref: '#/components/responses/Problem'}
        '413': {$ref: '#/components/responses/Problem'}
        '415': {$ref: '#/components/responses/Problem'}
        '422': {$ref: '#/components/responses/Problem'}
        '503': {$ref: '#/components/responses/Problem'}
components:
  securitySchemes:
    bearer: {type: http, scheme: bearer}
  parameters:
    Id:
      name: id
      in: path
      required: true
      schema: {type: string, format: uuid}
  responses:
    Problem:
      description: an error (RFC 7807)
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
    TooMany:
      description: too many calibrations, jobs and depth maps waiting for a worker (--max-queued); retry after the given seconds
      headers:
        Retry-After: {schema: {type: integer}}
      content:
        application/problem+json:
          schema: {$ref: '#/components/schemas/Problem'}
  schemas:
    Problem:
      type: object
      required: [type, title, status, detail]
      properties:
        type: {type: string, example: /problems/invalid-input, description: 'one of /problems/{bad-request, unauthorized, not-found, method-not-allowed, request-timeout, conflict, payload-too-large, unsupported-media-type, invalid-input, too-many-requests, internal, unavailable}'}
        title: {type: string, example: Unprocessable Entity}
        status: {type: integer, example: 422}
        detail: {type: string, description: what is wrong (5xx - a generic text; internals are only logged)}
    Calibration:
      type: object
      properties:
        id: {type: string, format: uuid}
        state: {type: string, enum: [queued, running, done, failed]}
        error: {type: string, description: 'when failed; "interrupted" if the server stopped while it was queued or running'}
        created_unix_s: {type: integer}
        source_name: {type: string}
        summary: {type: object, description: CalibrationSummary (as printed by ckm calibration show --json) when done}
    Job:
      type: object
      properties:
        id: {type: string, format: uuid}
        kind: {type: string, enum: [job, session]}
        calibration_id: {type: string, format: uuid}
        state: {type: string, enum: [queued, running, done, failed, cancelled]}
        error: {type: string, description: 'when failed; "interrupted" after a server crash'}
        frames_done: {type: integer}
        frames_total: {type: integer}
        localizations: {type: integer}
        params: {type: object}
        created_unix_s: {type: integer}
        localizations_url: {type: string}
    Session:
      type: object
      properties:
        id: {type: string, format: uuid}
        calibration_id: {type: string, format: uuid}
        state: {type: string, enum: [open, closed, failed]}
        frames: {type: integer}
        localizations: {type: integer}
        job_id: {type: string, format: uuid}
        created_unix_s: {type: integer}
    Depthmap:
      type: object
      properties:
        id: {type: string, format: uuid}
        calibration_id: {type: string, format: uuid}
        state: {type: string, enum: [queued, running, done, failed]}
        error: {type: string, description: 'when failed; "interrupted" after a server crash'}
        params: {type: object, description: '{depthmap - the depth_map parameters used, page}'}
        summary: {type: object, description: 'summary.json of the run when done (schema ckm-depthmap/1)'}
        files: {type: object, additionalProperties: {type: string}, description: 'when done - output file name → URL'}
        created_unix_s: {type: integer}
    Design:
      type: object
      required: [conditions, grid, optimum]
      properties:
        conditions: {type: object, description: 'the grid and conditions used (alpha_waves, separation_nm, aperture, aperture_shift, aperture_shift_angle_deg, z_min_nm, z_max_nm, z_step_nm, photons, background, pixel_nm, roi_px, noise, sigma_z_limit_nm)'}
        grid:
          type: array
          description: one entry per design, alpha-major
          items:
            type: object
            properties:
              alpha_waves: {type: number}
              separation_nm: {type: number}
              mean_crlb_nm: {$ref: '#/components/schemas/AxisMeans'}
              responsivity: {type: number, nullable: true, description: 'nm of disparity per nm of z'}
              usable_range_nm: {type: array, nullable: true, items: {type: number}, minItems: 2, maxItems: 2, description: 'longest depth interval with monotonic disparity and σz ≤ sigma_z_limit_nm'}
        optimum:
          type: object
          nullable: true
          description: the design of least mean σz among those with a bound at every depth
          properties:
            alpha_waves: {type: number}
            separation_nm: {type: number}
            mean_crlb_nm: {$ref: '#/components/schemas/AxisMeans'}
    AxisMeans:
      type: object
      description: mean CRLB per axis over the depth range (nm); null where no depth has a bound
      properties:
        x: {type: number, nullable: true}
        y: {type: number, nullable: true}
        z: {type: number, nullable: true}
    LocTable:
      type: object
      description: JSON table; rows are arrays in the order of columns; frame 0-based; null = non-finite
      properties:
        columns: {type: array, items: {type: string}, example: [id, frame, x, y, z, sigma1, sigma2, intensity, offset, bkgstd, chi2, uncertainty_xy, uncertainty_z, uncertainty_x, uncertainty_y, disparity, status]}
        units: {type: object, additionalProperties: {type: string}}
        rows: {type: array, items: {type: array, items: {type: number, nullable: true}}}
        metadata: {type: object}
    Localization:
      type: object
      description: 'one localisation (NDJSON line); CSV headers in brackets'
      properties:
        id: {type: integer, description: '1-based row id ["id"]'}
        frame: {type: integer, description: 'frame, 0-based here, 1-based in CSV ["frame"]'}
        x: {type: number, description: 'nm, reference-channel frame ["x [nm]"]'}
        y: {type: number, description: 'nm ["y [nm]"]'}
        z: {type: number, description: 'nm, calibration-stack axial frame ["z [nm]"]'}
        sigma1: {type: number, description: 'nm, fitted Gaussian width ["sigma1 [nm]"]'}
        sigma2: {type: number, description: 'nm ["sigma2 [nm]"]'}
        intensity: {type: number, description: 'photons (e-), both channels ["intensity [photon]"]'}
        offset: {type: number, description: 'e-/px, fitted background ["offset [photon]"]'}
        bkgstd: {type: number, description: 'e-/px, background noise ["bkgstd [photon]"]'}
        chi2: {type: number, description: 'gaussian: residual sum of squares of both fits; spline-mle: the deviance ["chi2"]'}
        uncertainty_xy: {type: number, description: 'nm ["uncertainty_xy [nm]"]'}
        uncertainty_z: {type: number, description: 'nm ["uncertainty_z [nm]"]'}
        uncertainty_x: {type: number, description: 'nm ["uncertainty_x [nm]"]'}
        uncertainty_y: {type: number, description: 'nm ["uncertainty_y [nm]"]'}
        disparity: {type: number, description: 'nm, signed disparity ["disparity [nm]"]'}
        status: {type: integer, description: '0 converged, 1 iteration limit, 5 z clamped to the calibrated range, 6 outside the channel map (affine used), 7 spline-MLE goodness-of-fit flag (deviance or PSF scale), 8 spline MLE failed (Gaussian row kept) ["status"]'}
