openapi: 3.1.0
info:
  title: facefit
  version: 0.1.0
  description: >
    Photos of a person, with 2D facial landmarks, to a personalised, textured,
    animatable 3D head (glTF 2.0 binary). This version of the document defines the fit
    request and report shared by the command line (`facefit fit REQUEST.json --out DIR`)
    and the HTTP service; the service's paths follow.
paths: {}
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
          description: Seconds per stage (decode, cameras, deformation, texture, expressions, glb, total).
          additionalProperties:
            type: number
        peak_memory_bytes:
          type: integer
        metadata:
          type: object
