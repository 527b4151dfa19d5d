openapi: 3.1.0
info:
  title: facefit
  version: 0.1.0
  description: >
    Photos of a person, with 2D facial landmarks, to a personalised, textured,
    animatable 3D head (glTF 2.0 binary). This version of the document defines the fit
    request and report shared by the command line (`facefit fit REQUEST.json --out DIR`)
    and the HTTP service, and the service's paths. Every endpoint but /healthz, /readyz,
    /metrics and /api/openapi.yaml needs `Authorization: Bearer <key>`. Every error is
    an RFC 9457 problem (`application/problem+json`, schema Problem); a path that is
    not listed here is a 404 problem, a listed path with another method a 405 problem.
security:
  - bearer: []
paths:
  /v1/fits:
    post:
      operationId: submitFit
      summary: Submit a fit job
      description: >
        A `multipart/form-data` body: a part `request` with the fit request JSON and one
        binary part (JPEG or PNG) per view, named by that view's `photo`. The parts may
        come in any order; every view needs its photo and every photo part must be some
        view's. The job is queued and answered at once with 202; follow it with `GET`
        on `Location`, or its `events`. With `Idempotency-Key`, a repeat of the same key
        and body within 24 hours answers the existing job (202, `Idempotent-Replayed:
        true`), whatever the rate limits; the same key with a different body is a 422.
        Photos are decoded and re-encoded before they are stored (no EXIF, XMP or ICC
        data is kept; the EXIF focal length is copied into the stored request) and erased
        when the job ends (configurable).
      parameters:
        - name: Idempotency-Key
          in: header
          required: false
          description: 1 to 255 visible ASCII characters.
          schema:
            type: string
            minLength: 1
            maxLength: 255
            pattern: "^[!-~]([ -~]*[!-~])?$"
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              type: object
              required: [request]
              maxProperties: 6
              properties:
                request:
                  $ref: "#/components/schemas/FitRequest"
              additionalProperties:
                type: string
                format: binary
                description: A photo (JPEG or PNG), named by a view's `photo`.
            encoding:
              request:
                contentType: application/json
      responses:
        "202":
          description: The job is queued (or, with a replayed Idempotency-Key, the existing job).
          headers:
            Location:
              required: true
              description: The job's URL, `/v1/fits/{id}`.
              schema:
                type: string
            Retry-After:
              $ref: "#/components/headers/PollRetryAfter"
            Idempotent-Replayed:
              required: false
              description: "`true` when the answer is an existing job of the same Idempotency-Key and body."
              schema:
                type: string
                enum: ["true"]
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/FitJob"
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "413":
          $ref: "#/components/responses/TooLarge"
        "415":
          $ref: "#/components/responses/UnsupportedMediaType"
        "422":
          $ref: "#/components/responses/Unprocessable"
        "408":
          $ref: "#/components/responses/RequestTimeout"
        "429":
          $ref: "#/components/responses/TooManyRequests"
        "503":
          $ref: "#/components/responses/Unavailable"
    get:
      operationId: listFits
      summary: The tenant's fit jobs, newest first
      parameters:
        - name: status
          in: query
          required: false
          schema:
            $ref: "#/components/schemas/FitStatus"
        - name: limit
          in: query
          required: false
          schema:
            type: integer
            minimum: 1
            maximum: 100
            default: 20
        - name: cursor
          in: query
          required: false
          description: A `next_cursor` of a previous page.
          schema:
            type: string
      responses:
        "200":
          description: A page of jobs.
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/FitPage"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "422":
          $ref: "#/components/responses/Unprocessable"
  /v1/fits/{id}:
    parameters:
      - $ref: "#/components/parameters/JobId"
    get:
      operationId: getFit
      summary: A fit job
      responses:
        "200":
          description: The job.
          headers:
            Retry-After:
              $ref: "#/components/headers/PollRetryAfter"
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/FitJob"
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "404":
          $ref: "#/components/responses/NotFound"
    delete:
      operationId: deleteFit
      summary: Cancel a fit job if it runs, then erase its photos, results and record
      responses:
        "204":
          description: Erased.
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "404":
          $ref: "#/components/responses/NotFound"
  /v1/fits/{id}/cancel:
    parameters:
      - $ref: "#/components/parameters/JobId"
    post:
      operationId: cancelFit
      summary: Cancel a fit job
      description: >
        A queued job is canceled at once, a running one at its next stage boundary
        (`cancel_requested` is then true until it is). A finished job is answered as is.
      responses:
        "202":
          description: The job, with the cancellation requested.
          headers:
            Location:
              required: false
              description: The job's URL, `/v1/fits/{id}`.
              schema:
                type: string
            Retry-After:
              $ref: "#/components/headers/PollRetryAfter"
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/FitJob"
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "404":
          $ref: "#/components/responses/NotFound"
  /v1/fits/{id}/events:
    parameters:
      - $ref: "#/components/parameters/JobId"
    get:
      operationId: fitEvents
      summary: Server-Sent Events following a fit job
      description: >
        A `progress` event on every change of the job and a final `done` event once it
        has ended, each with the job resource (FitJob JSON) as data; a `deleted` event
        (data: the job id) if the job is erased while followed. Comments keep the
        connection alive every 15 seconds. The stream ends after `done` or `deleted`.
      responses:
        "200":
          description: The event stream; the schema is that of one event.
          content:
            text/event-stream:
              schema:
                type: object
                required: [event, data]
                oneOf:
                  - properties:
                      event:
                        type: string
                        enum: [progress, done]
                      data:
                        type: string
                        description: The job resource, as JSON.
                        contentMediaType: application/json
                        contentSchema:
                          $ref: "#/components/schemas/FitJob"
                  - properties:
                      event:
                        const: deleted
                      data:
                        type: string
                        description: The job id.
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "404":
          $ref: "#/components/responses/NotFound"
  /v1/fits/{id}/result.glb:
    parameters:
      - $ref: "#/components/parameters/JobId"
    get:
      operationId: getFitResult
      summary: The fitted head (glTF 2.0 binary)
      responses:
        "200":
          description: The GLB.
          content:
            model/gltf-binary:
              schema:
                type: string
                format: binary
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "404":
          $ref: "#/components/responses/NotFound"
        "409":
          $ref: "#/components/responses/NotReady"
  /v1/fits/{id}/texture.png:
    parameters:
      - $ref: "#/components/parameters/JobId"
    get:
      operationId: getFitTexturePng
      summary: The texture, when the fit's `texture_format` is `png`
      responses:
        "200":
          description: The texture.
          content:
            image/png:
              schema:
                type: string
                format: binary
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "404":
          $ref: "#/components/responses/NotFound"
        "409":
          $ref: "#/components/responses/NotReady"
  /v1/fits/{id}/texture.jpg:
    parameters:
      - $ref: "#/components/parameters/JobId"
    get:
      operationId: getFitTextureJpeg
      summary: The texture, when the fit's `texture_format` is `jpeg`
      responses:
        "200":
          description: The texture.
          content:
            image/jpeg:
              schema:
                type: string
                format: binary
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "404":
          $ref: "#/components/responses/NotFound"
        "409":
          $ref: "#/components/responses/NotReady"
  /v1/fits/{id}/report.json:
    parameters:
      - $ref: "#/components/parameters/JobId"
    get:
      operationId: getFitReport
      summary: The fit report
      responses:
        "200":
          description: The report.
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/FitReport"
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "404":
          $ref: "#/components/responses/NotFound"
        "409":
          $ref: "#/components/responses/NotReady"
  /v1/fits/{id}/previews/{name}:
    parameters:
      - $ref: "#/components/parameters/JobId"
      - name: name
        in: path
        required: true
        description: A preview's file name, as linked from the job's `links.previews`.
        schema:
          type: string
          minLength: 1
    get:
      operationId: getFitPreview
      summary: A preview image (a photo with the fitted mesh over it, or a render)
      responses:
        "200":
          description: The preview.
          content:
            image/jpeg:
              schema:
                type: string
                format: binary
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "404":
          $ref: "#/components/responses/NotFound"
        "409":
          $ref: "#/components/responses/NotReady"
  /v1/deform:
    post:
      operationId: deform
      summary: An elastic edit of the template, answered with the GLB
      requestBody:
        required: true
        content:
          application/json:
            schema:
              $ref: "#/components/schemas/Edit"
      responses:
        "200":
          description: The deformed template.
          content:
            model/gltf-binary:
              schema:
                type: string
                format: binary
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "413":
          $ref: "#/components/responses/TooLarge"
        "422":
          $ref: "#/components/responses/Unprocessable"
  /v1/templates:
    get:
      operationId: listTemplates
      summary: The templates a fit can use
      responses:
        "200":
          description: The templates.
          content:
            application/json:
              schema:
                type: object
                additionalProperties: false
                required: [items]
                properties:
                  items:
                    type: array
                    items:
                      $ref: "#/components/schemas/TemplateInfo"
        "401":
          $ref: "#/components/responses/Unauthorized"
  /v1/landmark-schemes/{name}:
    parameters:
      - name: name
        in: path
        required: true
        schema:
          type: string
          minLength: 1
          example: ibug68
    get:
      operationId: getLandmarkScheme
      summary: A landmark scheme, with each landmark's position on the template
      responses:
        "200":
          description: The scheme.
          content:
            application/json:
              schema:
                $ref: "#/components/schemas/Scheme"
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "404":
          $ref: "#/components/responses/NotFound"
  /healthz:
    get:
      operationId: healthz
      summary: Liveness
      security: []
      responses:
        "200":
          description: The process is up.
          content:
            text/plain:
              schema:
                type: string
                const: "ok\n"
  /readyz:
    get:
      operationId: readyz
      summary: Readiness
      security: []
      responses:
        "200":
          description: Ready to serve (the database answers).
          content:
            text/plain:
              schema:
                type: string
                const: "ready\n"
        "503":
          $ref: "#/components/responses/Unavailable"
  /metrics:
    get:
      operationId: metrics
      summary: Prometheus metrics (text exposition format 0.0.4)
      security: []
      responses:
        "200":
          description: The metrics.
          content:
            text/plain:
              schema:
                type: string
  /api/openapi.yaml:
    get:
      operationId: openapi
      summary: This document
      security: []
      responses:
        "200":
          description: The OpenAPI document.
          content:
            application/yaml:
              schema:
                type: object
                required: [openapi, info, paths]
components:
  schemas:
    FitRequest:
      type: object
      additionalProperties: false
      required: [scheme, views]
      properties:
        template:
          type: string
          enum: [default]
          default: default
        scheme:
          type: string
          enum: [ibug68, facefit48]
        views:
          type: array
          minItems: 1
          maxItems: 5
          items:
            $ref: "#/components/schemas/FitView"
        options:
          $ref: "#/components/schemas/FitOptions"
        metadata:
          type: object
          description: Free-form client data, returned as given in the report.
        webhook:
          $ref: "#/components/schemas/Webhook"
    Webhook:
      type: object
      additionalProperties: false
      required: [url, secret]
      description: >
        `POST /v1/fits` only: when the job ends, facefit POSTs a `fit.succeeded`,
        `fit.failed` or `fit.canceled` event to `url`, signed per the Standard Webhooks
        specification (`webhook-id`, `webhook-timestamp`, `webhook-signature: v1,…`,
        HMAC-SHA256 with `secret`). Redirects are not followed; deliveries that fail are
        retried with exponential backoff.
      properties:
        url:
          type: string
          format: uri
          pattern: "^https?://"
        secret:
          type: string
          pattern: "^whsec_[A-Za-z0-9+/=]+$"
          description: "`whsec_` followed by the base64 of 24 to 64 random bytes."
    FitView:
      type: object
      additionalProperties: false
      required: [name, photo, landmarks]
      properties:
        name:
          type: string
          enum: [front, left_45, right_45, left_profile, right_profile]
        photo:
          type: string
          description: >
            The photo (JPEG or PNG): a path relative to the request document on the
            command line; the name of the multipart part that carries it in the API.
        landmarks:
          type: object
          description: >
            Landmark name → [x, y] in image pixels after EXIF orientation (x right,
            y down, pixel centres at +0.5). A view lists only the landmarks it shows.
          additionalProperties:
            type: array
            items:
              type: number
            minItems: 2
            maxItems: 2
        focal_px:
          type: number
          exclusiveMinimum: 0
          description: Focal length in pixels, if known (overrides EXIF).
        yaw_deg:
          type: number
          description: The camera's yaw, degrees, positive towards the subject's left.
    FitOptions:
      type: object
      additionalProperties: false
      properties:
        method:
          type: string
          enum: [regionwise, multilevel, global]
          default: regionwise
        texture_size:
          type: integer
          enum: [512, 1024, 2048, 4096]
          default: 2048
        texture_format:
          type: string
          enum: [png, jpeg]
          default: png
        uv_mode:
          type: string
          enum: [template, cylindrical]
          default: template
        expressions:
          type: boolean
          default: true
        blendshapes:
          type: boolean
          default: true
        blendshape_names:
          type: string
          enum: [template, arkit]
          default: template
        animation:
          type: boolean
          default: true
        previews:
          type: boolean
          default: true
    FitReport:
      type: object
      required: [facefit_version, template, scheme, cameras, residuals_px, outliers,
                 warnings, landmarks_3d, deformation, texture, morph_targets, timings_s]
      properties:
        facefit_version:
          type: string
        template:
          type: string
        scheme:
          type: string
        cameras:
          type: array
          description: >
            Per used view, the camera in OpenCV axes (x right, y down, z forward):
            world → camera x_c = R X + t, X in the GLB's frame (metres).
          items:
            type: object
            required: [view, focal_px, rotation, translation, reprojection_rms_px]
            properties:
              view:
                type: string
              focal_px:
                type: number
              rotation:
                type: array
                description: 3×3, row-major.
                items:
                  type: number
                minItems: 9
                maxItems: 9
              translation:
                type: array
                items:
                  type: number
                minItems: 3
                maxItems: 3
              reprojection_rms_px:
                type: number
        residuals_px:
          type: object
          description: View → landmark → reprojection error (pixels) of each landmark used.
          additionalProperties:
            type: object
            additionalProperties:
              type: number
        outliers:
          type: array
          items:
            type: object
            required: [view, landmark, error_px]
            properties:
              view:
                type: string
              landmark:
                type: string
              error_px:
                type: number
        warnings:
          type: array
          items:
            type: string
        landmarks_3d:
          type: object
          additionalProperties:
            type: array
            items:
              type: number
            minItems: 3
            maxItems: 3
        deformation:
          type: object
          required: [method, max_residual_m]
          properties:
            method:
              type: string
            levels:
              type: array
              description: The thinning levels, coarsest first (landmark names).
              items:
                type: array
                items:
                  type: string
            max_residual_m:
              type: number
        texture:
          type: object
          required: [size, format, uv_mode, view_share, filled_share, warnings]
          properties:
            size:
              type: integer
            format:
              type: string
            uv_mode:
              type: string
            view_share:
              type: object
              additionalProperties:
                type: number
            filled_share:
              type: number
            warnings:
              type: array
              items:
                type: string
        morph_targets:
          type: array
          items:
            type: string
        timings_s:
          type: object
          description: Seconds per stage (decode, cameras, deformation, texture, expressions, glb, total). Texture and expressions run side by side, so their times overlap.
          additionalProperties:
            type: number
        peak_memory_bytes:
          type: integer
        metadata:
          type: object
    FitStatus:
      type: string
      enum: [queued, running, succeeded, failed, canceled]
    FitJob:
      type: object
      description: A fit job.
      additionalProperties: false
      required: [id, status, created_at, updated_at, attempts, cancel_requested,
                 photos_erased, progress, links]
      properties:
        id:
          type: string
          pattern: "^fit_[0-9a-f]{24}$"
        status:
          $ref: "#/components/schemas/FitStatus"
        created_at:
          type: string
          format: date-time
        updated_at:
          type: string
          format: date-time
        started_at:
          type: string
          format: date-time
          description: When the first attempt started; absent while queued.
        finished_at:
          type: string
          format: date-time
          description: When the job ended; absent until then.
        attempts:
          type: integer
          minimum: 0
          description: Attempts started so far (a crashed worker's attempt counts).
        cancel_requested:
          type: boolean
        photos_erased:
          type: boolean
          description: The source photos have been erased (by default when the job ends).
        progress:
          type: object
          additionalProperties: false
          required: [stage, fraction]
          properties:
            stage:
              type: string
              description: >
                `queued`, `starting`, the stage running or last finished (`cameras`,
                `deformation`, `texture`, `expressions`, `previews`), or `done`.
            fraction:
              type: number
              minimum: 0
              maximum: 1
              description: Of the whole job.
        error:
          $ref: "#/components/schemas/Problem"
          description: Why a failed job failed.
        links:
          type: object
          additionalProperties: false
          required: [self, events]
          properties:
            self:
              type: string
            events:
              type: string
            result:
              type: string
              description: The GLB, once the job has succeeded.
            texture:
              type: string
              description: The texture (`texture.png` or `texture.jpg`), once the job has succeeded.
            report:
              type: string
              description: The report, once the job has succeeded.
            previews:
              type: object
              description: Preview name → its URL; absent when there are none.
              additionalProperties:
                type: string
    FitPage:
      type: object
      additionalProperties: false
      required: [items]
      properties:
        items:
          type: array
          items:
            $ref: "#/components/schemas/FitJob"
        next_cursor:
          type: string
          description: Pass as `cursor` for the next page; absent on the last.
    Edit:
      type: object
      additionalProperties: false
      required: [template, scheme, displacements]
      description: An elastic edit of a template (`facefit deform EDIT.json`).
      properties:
        template:
          type: string
          enum: [default]
        scheme:
          type: string
          enum: [ibug68, facefit48]
        method:
          type: string
          enum: [regionwise, multilevel, global]
          default: regionwise
        displacements:
          type: object
          description: Landmark name → displacement [dx, dy, dz], metres, template space.
          additionalProperties:
            type: array
            items:
              type: number
            minItems: 3
            maxItems: 3
    TemplateInfo:
      type: object
      additionalProperties: false
      required: [name, description, vertices, triangles, landmark_schemes, regions, morph_targets]
      properties:
        name:
          type: string
        description:
          type: string
        vertices:
          type: integer
          minimum: 0
        triangles:
          type: integer
          minimum: 0
        landmark_schemes:
          type: array
          items:
            type: string
        regions:
          type: array
          items:
            type: string
        morph_targets:
          type: integer
          minimum: 0
    Scheme:
      type: object
      additionalProperties: false
      required: [name, description, template, landmarks]
      properties:
        name:
          type: string
        description:
          type: string
        template:
          type: string
        landmarks:
          type: array
          items:
            type: object
            additionalProperties: false
            required: [name, description, region, region_id, mirror, silhouette, views,
                       template_position]
            properties:
              name:
                type: string
              description:
                type: string
              region:
                type: string
              region_id:
                type: integer
                minimum: 0
                maximum: 255
              mirror:
                type: [string, "null"]
                description: The mirrored landmark, if any.
              silhouette:
                type: boolean
                description: A silhouette (contour) point rather than a fixed surface point.
              views:
                type: array
                description: Views in which the landmark is normally visible.
                items:
                  type: string
                  enum: [front, left_45, right_45, left_profile, right_profile]
              template_position:
                type: array
                description: >
                  Position on the template, metres, Y-up, face toward +Z (nulls when the
                  template does not bind the scheme).
                items:
                  type: [number, "null"]
                minItems: 3
                maxItems: 3
    Problem:
      type: object
      description: RFC 9457 problem details.
      additionalProperties: false
      required: [type, title, status, detail]
      properties:
        type:
          type: string
          format: uri-reference
          description: "`urn:facefit:problem:KIND`."
        title:
          type: string
        status:
          type: integer
          minimum: 400
          maximum: 599
        detail:
          type: string
        field:
          type: string
          description: The request field (`request.views[2].landmarks`), multipart part or header at fault.
  parameters:
    JobId:
      name: id
      in: path
      required: true
      schema:
        type: string
        minLength: 1
  headers:
    PollRetryAfter:
      required: false
      description: Seconds to wait before polling again; present while the job is unfinished.
      schema:
        type: integer
        minimum: 1
    RetryAfter:
      required: true
      description: Seconds to wait before trying again.
      schema:
        type: integer
        minimum: 1
  responses:
    BadRequest:
      description: The request could not be read (a malformed multipart body, or a path segment that is not valid percent-encoded UTF-8).
      content:
        application/problem+json:
          schema:
            $ref: "#/components/schemas/Problem"
    Unauthorized:
      description: No API key, or not a valid one.
      headers:
        WWW-Authenticate:
          required: true
          schema:
            type: string
            const: Bearer
      content:
        application/problem+json:
          schema:
            $ref: "#/components/schemas/Problem"
    NotFound:
      description: No such job (of this tenant), file or scheme.
      content:
        application/problem+json:
          schema:
            $ref: "#/components/schemas/Problem"
    NotReady:
      description: The job has not succeeded (yet); `Retry-After` while it is unfinished.
      headers:
        Retry-After:
          $ref: "#/components/headers/PollRetryAfter"
      content:
        application/problem+json:
          schema:
            $ref: "#/components/schemas/Problem"
    TooLarge:
      description: The body, a part or a photo is larger than the limits.
      content:
        application/problem+json:
          schema:
            $ref: "#/components/schemas/Problem"
    UnsupportedMediaType:
      description: The body is not multipart/form-data, or a photo is neither JPEG nor PNG.
      content:
        application/problem+json:
          schema:
            $ref: "#/components/schemas/Problem"
    Unprocessable:
      description: A value is invalid; `field` names it.
      content:
        application/problem+json:
          schema:
            $ref: "#/components/schemas/Problem"
    TooManyRequests:
      description: The tenant submits too fast, or has too many unfinished fits.
      headers:
        Retry-After:
          $ref: "#/components/headers/RetryAfter"
      content:
        application/problem+json:
          schema:
            $ref: "#/components/schemas/Problem"
    RequestTimeout:
      description: The request (an upload, included) was not received and answered within
        `limits.request_timeout_s` (120 s by default).
      content:
        application/problem+json:
          schema:
            $ref: "#/components/schemas/Problem"
    Unavailable:
      description: facefit is shutting down, its queue is full, it is receiving as many
        uploads as it accepts at once, or its database is busy.
      headers:
        Retry-After:
          $ref: "#/components/headers/RetryAfter"
      content:
        application/problem+json:
          schema:
            $ref: "#/components/schemas/Problem"
  securitySchemes:
    bearer:
      type: http
      scheme: bearer
      description: "An API key, `ff_<id>_<secret>`: `facefit keys create --data DIR --tenant NAME`."
