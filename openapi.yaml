openapi: 3.1.0
info:
  title: sysid service
  description: 'System identification as a service. Upload input/output records (JSON, CSV, MCAP),

    submit identification jobs (order sweep, ...), poll their status, fetch result documents and curves.

    Errors are RFC 9457 problem details (`application/problem+json`).'
  version: 0.1.0
paths:
  /healthz:
    get:
      tags:
      - health
      summary: The API process is up
      operationId: healthz_healthz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
        '422':
          description: Unprocessable content
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /readyz:
    get:
      tags:
      - health
      summary: Broker and storage are usable
      operationId: readyz_readyz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
        '503':
          description: Service Unavailable
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Unprocessable content
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/records:
    post:
      tags:
      - records
      summary: Upload a record
      description: Upload a record in one of the formats of the README's table, raw or as a multipart ``file`` part.
      operationId: upload_record_v1_records_post
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
      parameters:
      - name: dt
        in: query
        required: false
        schema:
          anyOf:
          - type: number
            exclusiveMinimum: 0
          - type: 'null'
          description: Sample time (s) for CSV without a time column.
          title: Dt
        description: Sample time (s) for CSV without a time column.
      - name: t0
        in: query
        required: false
        schema:
          anyOf:
          - type: number
          - type: 'null'
          description: Start time (s) for CSV without a time column.
          title: T0
        description: Start time (s) for CSV without a time column.
      - name: name
        in: query
        required: false
        schema:
          anyOf:
          - type: string
            maxLength: 200
          - type: 'null'
          description: Record name.
          title: Name
        description: Record name.
      - name: resample
        in: query
        required: false
        schema:
          anyOf:
          - const: linear
            type: string
          - type: 'null'
          description: Interpolate non-uniform timestamps onto a uniform grid instead of refusing them.
          title: Resample
        description: Interpolate non-uniform timestamps onto a uniform grid instead of refusing them.
      - name: time_column
        in: query
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          description: 'Tables: name of the time column (default time or t).'
          title: Time Column
        description: 'Tables: name of the time column (default time or t).'
      - name: names
        in: query
        required: false
        schema:
          anyOf:
          - type: string
            maxLength: 2000
          - type: 'null'
          description: 'Tables: comma-separated channel names for the columns (replacing a header row or the default c0, c1,
            ...).'
          title: Names
        description: 'Tables: comma-separated channel names for the columns (replacing a header row or the default c0, c1,
          ...).'
      - name: columns
        in: query
        required: false
        schema:
          anyOf:
          - type: string
            maxLength: 2000
          - type: 'null'
          description: 'Tables: comma-separated names of the channels to keep.'
          title: Columns
        description: 'Tables: comma-separated names of the channels to keep.'
      - name: topics
        in: query
        required: false
        schema:
          anyOf:
          - type: string
            maxLength: 2000
          - type: 'null'
          description: 'MCAP: comma-separated topics to read (default all).'
          title: Topics
        description: 'MCAP: comma-separated topics to read (default all).'
      - name: fields
        in: query
        required: false
        schema:
          anyOf:
          - type: string
            maxLength: 2000
          - type: 'null'
          description: 'MCAP: comma-separated fields (or channel names topic/field) to keep (default all numeric fields).'
          title: Fields
        description: 'MCAP: comma-separated fields (or channel names topic/field) to keep (default all numeric fields).'
      - name: time_source
        in: query
        required: false
        schema:
          anyOf:
          - type: string
            maxLength: 200
          - type: 'null'
          description: 'MCAP: log_time (default), publish_time, or a message field holding the time (seconds, or a ROS time
            {sec, nanosec} such as header/stamp).'
          title: Time Source
        description: 'MCAP: log_time (default), publish_time, or a message field holding the time (seconds, or a ROS time
          {sec, nanosec} such as header/stamp).'
      responses:
        '201':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/RecordSummary'
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '400':
          description: Bad Request
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '413':
          description: Request Entity Too Large
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '415':
          description: Unsupported Media Type
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Unprocessable Entity
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Service Unavailable
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      requestBody:
        required: true
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/RecordData'
          text/csv:
            schema:
              type: string
            example: 'time,u,y

              0.0,1.0,0.0

              0.01,0.5,0.1

              '
          application/x-mcap:
            schema:
              type: string
              format: binary
          multipart/form-data:
            schema:
              type: object
              required:
              - file
              properties:
                file:
                  type: string
                  format: binary
    get:
      tags:
      - records
      summary: List records (newest first)
      operationId: list_records_v1_records_get
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
      parameters:
      - name: page_size
        in: query
        required: false
        schema:
          type: integer
          maximum: 200
          minimum: 1
          default: 50
          title: Page Size
      - name: page_token
        in: query
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: Page Token
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/RecordPage'
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '400':
          description: Bad Request
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Validation Error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/records/{record_id}:
    get:
      tags:
      - records
      summary: A record's summary
      operationId: get_record_v1_records__record_id__get
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
      parameters:
      - name: record_id
        in: path
        required: true
        schema:
          type: string
          title: Record Id
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/RecordSummary'
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: Not Found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Validation Error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
    delete:
      tags:
      - records
      summary: Delete a record
      operationId: delete_record_v1_records__record_id__delete
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
      parameters:
      - name: record_id
        in: path
        required: true
        schema:
          type: string
          title: Record Id
      responses:
        '204':
          description: Successful Response
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: Not Found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Validation Error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/records/{record_id}/data:
    get:
      tags:
      - records
      summary: Download a record's samples
      description: 'The samples in the upload''s own shape (``json``: dt, t0, channels) or as CSV with a time column.'
      operationId: get_record_data_v1_records__record_id__data_get
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
      parameters:
      - name: record_id
        in: path
        required: true
        schema:
          type: string
          title: Record Id
      - name: format
        in: query
        required: false
        schema:
          enum:
          - json
          - csv
          type: string
          default: json
          title: Format
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/RecordData'
            text/csv:
              schema:
                type: string
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: Not Found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Validation Error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/jobs:
    post:
      tags:
      - jobs
      summary: Submit a job
      description: 'Validate and queue a job: ``202`` with the job and ``Location: /v1/jobs/{id}`` (with ``wait``, the

        job as it is when it ends or the time is up).'
      operationId: submit_job_v1_jobs_post
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
      parameters:
      - name: wait
        in: query
        required: false
        schema:
          anyOf:
          - type: number
            maximum: 60
            minimum: 0
          - type: 'null'
          description: Answer as soon as the job is terminal (succeeded, failed, canceled), or after this many seconds with
            the job as it is then (no polling needed).
          title: Wait
        description: Answer as soon as the job is terminal (succeeded, failed, canceled), or after this many seconds with
          the job as it is then (no polling needed).
      - name: idempotency-key
        in: header
        required: false
        schema:
          anyOf:
          - type: string
            maxLength: 200
          - type: 'null'
          description: Retrying a submission with the same key returns the first job (as long as that job exists); the same
            key with a different body is refused (422).
          title: Idempotency-Key
        description: Retrying a submission with the same key returns the first job (as long as that job exists); the same
          key with a different body is refused (422).
      requestBody:
        required: true
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/JobSpec'
      responses:
        '202':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobView'
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: Not Found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: Conflict
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Unprocessable Entity
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Service Unavailable
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '400':
          description: Bad request
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '413':
          description: Content too large
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '415':
          description: Unsupported media type
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
    get:
      tags:
      - jobs
      summary: List jobs (newest first)
      description: 'A page from the listing index (service/index.py); the body is the documents as stored, so it is

        sent without another validation pass (``JobPage`` documents it).'
      operationId: list_jobs_v1_jobs_get
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
      parameters:
      - name: status
        in: query
        required: false
        schema:
          anyOf:
          - enum:
            - queued
            - running
            - succeeded
            - failed
            - canceled
            type: string
          - type: 'null'
          title: Status
      - name: kind
        in: query
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: Kind
      - name: record_id
        in: query
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: Record Id
      - name: page_size
        in: query
        required: false
        schema:
          type: integer
          maximum: 200
          minimum: 1
          default: 50
          title: Page Size
      - name: page_token
        in: query
        required: false
        schema:
          anyOf:
          - type: string
          - type: 'null'
          title: Page Token
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobPage'
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '400':
          description: Bad Request
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Unprocessable Entity
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/jobs/batch:
    post:
      tags:
      - jobs
      summary: Submit several jobs
      description: 'All-or-nothing: every spec is validated first; if one is refused, none is queued.'
      operationId: submit_batch_v1_jobs_batch_post
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/BatchSpec'
        required: true
      responses:
        '202':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/BatchResult'
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '413':
          description: Request Entity Too Large
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Unprocessable Entity
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Service Unavailable
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '400':
          description: Bad request
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '415':
          description: Unsupported media type
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
  /v1/jobs/{job_id}:
    get:
      tags:
      - jobs
      summary: A job's status and progress
      operationId: get_job_v1_jobs__job_id__get
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      - name: wait
        in: query
        required: false
        schema:
          anyOf:
          - type: number
            maximum: 60
            minimum: 0
          - type: 'null'
          description: Answer as soon as the job is terminal (succeeded, failed, canceled), or after this many seconds with
            the job as it is then (no polling needed).
          title: Wait
        description: Answer as soon as the job is terminal (succeeded, failed, canceled), or after this many seconds with
          the job as it is then (no polling needed).
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobView'
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: Not Found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Validation Error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
    delete:
      tags:
      - jobs
      summary: Delete a job and its results
      description: Delete a job with its result, curves and artifacts (a queued or running job is canceled first).
      operationId: delete_job_v1_jobs__job_id__delete
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      responses:
        '204':
          description: Successful Response
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: Not Found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Validation Error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/jobs/{job_id}/cancel:
    post:
      tags:
      - jobs
      summary: Cancel a job
      description: 'Cancel a queued job, or stop a running one (its executor process is killed): it ends ``canceled``.'
      operationId: cancel_job_v1_jobs__job_id__cancel_post
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      responses:
        '202':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobView'
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: Not Found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: Conflict
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Validation Error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/jobs/{job_id}/result:
    get:
      tags:
      - jobs
      summary: The job's result document
      description: The kind's result document with the envelope (kind, params, record_id, channels, elapsed_s, ...).
      operationId: get_result_v1_jobs__job_id__result_get
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema: {}
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: Not Found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: Conflict
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Validation Error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/jobs/{job_id}/curves:
    get:
      tags:
      - jobs
      summary: The job's curves
      operationId: list_curves_v1_jobs__job_id__curves_get
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/CurveList'
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: Not Found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: Conflict
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Validation Error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/jobs/{job_id}/curves/{name}:
    get:
      tags:
      - jobs
      summary: One curve
      operationId: get_curve_v1_jobs__job_id__curves__name__get
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      - name: name
        in: path
        required: true
        schema:
          type: string
          title: Name
      - name: format
        in: query
        required: false
        schema:
          enum:
          - json
          - csv
          type: string
          default: json
          title: Format
      - name: max_points
        in: query
        required: false
        schema:
          anyOf:
          - type: integer
            maximum: 10000000
            minimum: 4
          - type: 'null'
          description: 'Thin to max_points points (at least 2 x number of series + 2 are allowed): the first and last samples,
            each bucket''s minimum and maximum of every series (peaks survive), and evenly spaced samples up to the budget.'
          title: Max Points
        description: 'Thin to max_points points (at least 2 x number of series + 2 are allowed): the first and last samples,
          each bucket''s minimum and maximum of every series (peaks survive), and evenly spaced samples up to the budget.'
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/CurveData'
            text/csv:
              schema:
                type: string
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: Not Found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: Conflict
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Validation Error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/jobs/{job_id}/artifacts:
    get:
      tags:
      - jobs
      summary: The job's binary artifacts
      operationId: list_artifacts_v1_jobs__job_id__artifacts_get
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ArtifactList'
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: Not Found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: Conflict
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Validation Error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/jobs/{job_id}/artifacts/{name}:
    get:
      tags:
      - jobs
      summary: Download one artifact
      operationId: get_artifact_v1_jobs__job_id__artifacts__name__get
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      - name: name
        in: path
        required: true
        schema:
          type: string
          title: Name
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema: {}
            application/octet-stream:
              schema:
                type: string
                format: binary
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: Not Found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: Conflict
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Validation Error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/jobs/{job_id}/events:
    get:
      tags:
      - events
      summary: A job's status and progress as server-sent events
      description: 'Event ``job`` (data: the job as ``GET /v1/jobs/{id}`` shows it) at once and on every change of its

        status or progress; the stream ends after the terminal state (``succeeded``, ``failed``,

        ``canceled``), and with an event ``deleted`` if the job is deleted meanwhile.'
      operationId: job_events_v1_jobs__job_id__events_get
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      - name: last-event-id
        in: header
        required: false
        schema:
          anyOf:
          - type: string
            maxLength: 200
          - type: 'null'
          description: 'Resume: the id of the last event received (its state).'
          title: Last-Event-Id
        description: 'Resume: the id of the last event received (its state).'
      responses:
        '200':
          description: Successful Response
          content:
            text/event-stream:
              itemSchema:
                type: object
                properties:
                  data:
                    type: string
                  event:
                    type: string
                  id:
                    type: string
                  retry:
                    type: integer
                    minimum: 0
              schema:
                type: string
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: Not Found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Validation Error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/events:
    get:
      tags:
      - events
      summary: Every job's status and progress changes as server-sent events
      description: 'Event ``job`` (data: ``{job_id, status, attempt, progress, at}``) for every change of every job

        (of ``kind``, on ``record_id``); the id is the event''s id in the broker''s event log. With

        ``Last-Event-ID``, every event missed since that id is sent first, in order, progress included (if

        the log no longer holds it: the current state of every job updated since).'
      operationId: all_events_v1_events_get
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
      parameters:
      - name: kind
        in: query
        required: false
        schema:
          anyOf:
          - type: string
            maxLength: 200
          - type: 'null'
          description: Only jobs of this kind.
          title: Kind
        description: Only jobs of this kind.
      - name: record_id
        in: query
        required: false
        schema:
          anyOf:
          - type: string
            maxLength: 200
          - type: 'null'
          description: Only jobs on this record.
          title: Record Id
        description: Only jobs on this record.
      - name: duration
        in: query
        required: false
        schema:
          type: number
          maximum: 86400
          exclusiveMinimum: 0
          description: End the stream after this many seconds (reconnect to go on).
          default: 3600
          title: Duration
        description: End the stream after this many seconds (reconnect to go on).
      - name: last-event-id
        in: header
        required: false
        schema:
          anyOf:
          - type: string
            maxLength: 200
          - type: 'null'
          description: 'Resume: the id of the last event received; the events missed since are sent first.'
          title: Last-Event-Id
        description: 'Resume: the id of the last event received; the events missed since are sent first.'
      responses:
        '200':
          description: Successful Response
          content:
            text/event-stream:
              itemSchema:
                type: object
                properties:
                  data:
                    type: string
                  event:
                    type: string
                  id:
                    type: string
                  retry:
                    type: integer
                    minimum: 0
              schema:
                type: string
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Validation Error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/jobs/{job_id}/export:
    get:
      tags:
      - jobs
      summary: 'The job as one file: MCAP with the record, every track and curve, and the result'
      description: 'The record''s channels (``/record``), every per-sample curve (``/tracks/<name>``), every other

        curve as arrays (``/curves/<name>``) and the result document (``/result``), as JSON messages with

        JSON schemas, timed on the record''s time axis.'
      operationId: export_job_v1_jobs__job_id__export_get
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      - name: format
        in: query
        required: false
        schema:
          const: mcap
          type: string
          description: mcap (JSON-schema messages; Foxglove)
          default: mcap
          title: Format
        description: mcap (JSON-schema messages; Foxglove)
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema: {}
            application/x-mcap:
              schema:
                type: string
                format: binary
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: Not Found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: Conflict
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Validation Error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/jobs/{job_id}/model:
    get:
      tags:
      - jobs
      summary: 'The job''s identified model(s): JSON, or a MATLAB file (?format=mat)'
      description: Polynomials, delay, sample time, operating point and state-space form of each output's model.
      operationId: get_model_v1_jobs__job_id__model_get
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      - name: format
        in: query
        required: false
        schema:
          enum:
          - json
          - mat
          type: string
          description: 'json: the model document; mat: MATLAB file.'
          default: json
          title: Format
        description: 'json: the model document; mat: MATLAB file.'
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema: {}
            application/x-matlab-data:
              schema:
                type: string
                format: binary
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: Not Found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: Conflict
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Validation Error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/kinds:
    get:
      tags:
      - kinds
      summary: Job kinds and their params
      operationId: list_kinds_v1_kinds_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                items:
                  $ref: '#/components/schemas/KindInfo'
                type: array
                title: Response List Kinds V1 Kinds Get
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Unprocessable content
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
  /v1/signals/prbs:
    get:
      tags:
      - signals
      summary: A maximal-length binary sequence (PRBS) as an excitation signal
      description: Generate ``sysid.signals.prbs(bits, amplitude=, clock=, periods=, offset=)`` sampled at ``dt``.
      operationId: get_prbs_v1_signals_prbs_get
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
      parameters:
      - name: bits
        in: query
        required: false
        schema:
          type: integer
          maximum: 24
          minimum: 3
          description: Shift-register length; period 2^bits - 1 chips.
          default: 10
          title: Bits
        description: Shift-register length; period 2^bits - 1 chips.
      - name: amplitude
        in: query
        required: false
        schema:
          type: number
          exclusiveMinimum: 0
          description: The signal switches between offset +- amplitude.
          default: 1.0
          title: Amplitude
        description: The signal switches between offset +- amplitude.
      - name: clock
        in: query
        required: false
        schema:
          type: integer
          minimum: 1
          description: Clock period in samples (samples per chip).
          default: 1
          title: Clock
        description: Clock period in samples (samples per chip).
      - name: periods
        in: query
        required: false
        schema:
          type: integer
          minimum: 1
          description: Number of whole periods.
          default: 1
          title: Periods
        description: Number of whole periods.
      - name: offset
        in: query
        required: false
        schema:
          type: number
          description: Level the signal switches around.
          default: 0.0
          title: Offset
        description: Level the signal switches around.
      - name: dt
        in: query
        required: false
        schema:
          type: number
          exclusiveMinimum: 0
          description: Sample time in seconds.
          default: 1.0
          title: Dt
        description: Sample time in seconds.
      - name: format
        in: query
        required: false
        schema:
          enum:
          - json
          - csv
          type: string
          description: json (record-data shape) or csv.
          default: json
          title: Format
        description: json (record-data shape) or csv.
      - name: store
        in: query
        required: false
        schema:
          type: boolean
          description: Also save the signal as a record.
          default: false
          title: Store
        description: Also save the signal as a record.
      - name: name
        in: query
        required: false
        schema:
          anyOf:
          - type: string
            maxLength: 200
          - type: 'null'
          description: Record name (store=true).
          title: Name
        description: Record name (store=true).
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema: {}
            text/csv:
              schema:
                type: string
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '201':
          description: Stored as a record (store=true); Location names it.
        '422':
          description: Unprocessable Entity
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/webhooks/secret:
    get:
      tags:
      - webhooks
      summary: The tenant's webhook secret
      description: The key of the HMAC-SHA256 ``X-Sysid-Signature`` of this tenant's webhook deliveries.
      operationId: get_secret_v1_webhooks_secret_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/WebhookSecretView'
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Unprocessable content
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
  /v1/webhooks/secret/rotate:
    post:
      tags:
      - webhooks
      summary: Replace the tenant's webhook secret
      description: A new random secret for this tenant; every delivery from now on (retries too) is signed with it.
      operationId: rotate_secret_v1_webhooks_secret_rotate_post
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/WebhookSecretView'
        '401':
          description: Unauthorized
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '429':
          description: Too Many Requests
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Unprocessable content
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '500':
          description: Internal server error
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      security:
      - HTTPBearer: []
      - APIKeyHeader: []
components:
  schemas:
    ArtifactList:
      properties:
        job_id:
          type: string
          title: Job Id
        artifacts:
          items:
            additionalProperties: true
            type: object
          type: array
          title: Artifacts
      type: object
      required:
      - job_id
      - artifacts
      title: ArtifactList
    BatchResult:
      properties:
        jobs:
          items:
            $ref: '#/components/schemas/JobView'
          type: array
          title: Jobs
      type: object
      required:
      - jobs
      title: BatchResult
    BatchSpec:
      properties:
        jobs:
          items:
            $ref: '#/components/schemas/JobSpec'
          type: array
          minItems: 1
          title: Jobs
        callback_url:
          anyOf:
          - type: string
            maxLength: 2000
            pattern: ^https?://[^\s]+$
          - type: 'null'
          title: Callback Url
          description: 'The webhook of every job of the batch that has no callback_url of its own: each job is posted there
            when it finishes (as a job''s callback_url).'
      additionalProperties: false
      type: object
      required:
      - jobs
      title: BatchSpec
    ChannelSummary:
      properties:
        name:
          type: string
          title: Name
        unit:
          anyOf:
          - type: string
          - type: 'null'
          title: Unit
        min:
          type: number
          title: Min
        max:
          type: number
          title: Max
        mean:
          type: number
          title: Mean
        std:
          type: number
          title: Std
      type: object
      required:
      - name
      - min
      - max
      - mean
      - std
      title: ChannelSummary
    CurveData:
      properties:
        name:
          type: string
          title: Name
        x_label:
          type: string
          title: X Label
        x:
          items:
            anyOf:
            - type: number
            - type: 'null'
          type: array
          title: X
        series:
          additionalProperties:
            items:
              anyOf:
              - type: number
              - type: 'null'
            type: array
          type: object
          title: Series
        units:
          additionalProperties:
            type: string
          type: object
          title: Units
        n_points:
          type: integer
          title: N Points
          description: Points returned (after thinning).
        n_points_total:
          type: integer
          title: N Points Total
          description: Points stored.
        description:
          type: string
          title: Description
          default: ''
      type: object
      required:
      - name
      - x_label
      - x
      - series
      - n_points
      - n_points_total
      title: CurveData
    CurveInfo:
      properties:
        name:
          type: string
          title: Name
        x_label:
          type: string
          title: X Label
        series:
          items:
            type: string
          type: array
          title: Series
        n_points:
          type: integer
          title: N Points
        units:
          additionalProperties:
            type: string
          type: object
          title: Units
        description:
          type: string
          title: Description
          default: ''
        href:
          type: string
          title: Href
      type: object
      required:
      - name
      - x_label
      - series
      - n_points
      - href
      title: CurveInfo
    CurveList:
      properties:
        job_id:
          type: string
          title: Job Id
        curves:
          items:
            $ref: '#/components/schemas/CurveInfo'
          type: array
          title: Curves
      type: object
      required:
      - job_id
      - curves
      title: CurveList
    Health:
      properties:
        status:
          type: string
          title: Status
        checks:
          additionalProperties:
            type: string
          type: object
          title: Checks
      type: object
      required:
      - status
      title: Health
    JobPage:
      properties:
        items:
          items:
            $ref: '#/components/schemas/JobView'
          type: array
          title: Items
        next_page_token:
          anyOf:
          - type: string
          - type: 'null'
          title: Next Page Token
      type: object
      required:
      - items
      title: JobPage
    JobSpec:
      properties:
        kind:
          type: string
          title: Kind
          description: Job kind, e.g. order_sweep (GET /v1/kinds lists them).
        record_id:
          type: string
          title: Record Id
        inputs:
          items:
            type: string
          type: array
          title: Inputs
          description: Input channel names.
        outputs:
          items:
            type: string
          type: array
          title: Outputs
          description: Output channel names.
        references:
          items:
            type: string
          type: array
          title: References
          description: Reference channel names (closed loop).
        validation_record_id:
          anyOf:
          - type: string
          - type: 'null'
          title: Validation Record Id
          description: 'Another record with the same channel names and sample time: the model is judged on it (simulation
            and k-step prediction fit, residual tests, compare curves).'
        validation:
          anyOf:
          - $ref: '#/components/schemas/ValidationSpec'
          - type: 'null'
          description: A split of the record into estimation and validation parts (fraction or start_time), and the prediction
            horizon.
        params:
          additionalProperties: true
          type: object
          title: Params
          description: 'The kind''s parameters (GET /v1/kinds; defaults filled in). Types are strict: an integer parameter
            takes a JSON integer (not true, "3", 3.5 or 3.0), a number a JSON number (2 is one; true and "2" are not), a boolean
            true or false; unknown names are refused (422).'
        callback_url:
          anyOf:
          - type: string
            maxLength: 2000
            pattern: ^https?://[^\s]+$
          - type: 'null'
          title: Callback Url
          description: 'When the job has succeeded, failed or been canceled, the service POSTs the job document here, signed
            with the tenant''s webhook secret (GET /v1/webhooks/secret; X-Sysid-Signature: t=<unix time>,v1=<hex HMAC-SHA256
            of ''<t>.<body>''>), retried with backoff; every delivery attempt is recorded in the job''s deliveries.'
      additionalProperties: false
      type: object
      required:
      - kind
      - record_id
      title: JobSpec
      description: 'What to run: a kind on some channels of a record.'
    JobView:
      properties:
        id:
          type: string
          title: Id
        kind:
          type: string
          title: Kind
        record_id:
          type: string
          title: Record Id
        inputs:
          items:
            type: string
          type: array
          title: Inputs
        outputs:
          items:
            type: string
          type: array
          title: Outputs
        references:
          items:
            type: string
          type: array
          title: References
        params:
          additionalProperties: true
          type: object
          title: Params
        status:
          type: string
          enum:
          - queued
          - running
          - succeeded
          - failed
          - canceled
          title: Status
        progress:
          $ref: '#/components/schemas/Progress'
        created_at:
          type: string
          title: Created At
        updated_at:
          type: string
          title: Updated At
        started_at:
          anyOf:
          - type: string
          - type: 'null'
          title: Started At
        finished_at:
          anyOf:
          - type: string
          - type: 'null'
          title: Finished At
        attempt:
          type: integer
          title: Attempt
          description: 1 for the first run; higher after a worker died and the job was re-run.
        error:
          anyOf:
          - additionalProperties: true
            type: object
          - type: 'null'
          title: Error
          description: A problem document when status is failed.
        cancel_requested:
          type: boolean
          title: Cancel Requested
          default: false
        elapsed_s:
          anyOf:
          - type: number
          - type: 'null'
          title: Elapsed S
        curves:
          items:
            type: string
          type: array
          title: Curves
        artifacts:
          items:
            type: string
          type: array
          title: Artifacts
        links:
          additionalProperties:
            type: string
          type: object
          title: Links
        callback_url:
          anyOf:
          - type: string
          - type: 'null'
          title: Callback Url
          description: Where the finished job is posted (webhook).
        deliveries:
          anyOf:
          - items:
              additionalProperties: true
              type: object
            type: array
          - type: 'null'
          title: Deliveries
          description: 'The webhook''s delivery attempts: delivery (the X-Sysid-Delivery id), event, attempt, at, status_code,
            ok, error.'
      type: object
      required:
      - id
      - kind
      - record_id
      - inputs
      - outputs
      - references
      - params
      - status
      - progress
      - created_at
      - updated_at
      - attempt
      title: JobView
    KindInfo:
      properties:
        name:
          type: string
          title: Name
        summary:
          type: string
          title: Summary
        inputs:
          items:
            anyOf:
            - type: integer
            - type: 'null'
          type: array
          title: Inputs
        outputs:
          items:
            anyOf:
            - type: integer
            - type: 'null'
          type: array
          title: Outputs
        references:
          items:
            anyOf:
            - type: integer
            - type: 'null'
          type: array
          title: References
        params_schema:
          additionalProperties: true
          type: object
          title: Params Schema
      type: object
      required:
      - name
      - summary
      - inputs
      - outputs
      - references
      - params_schema
      title: KindInfo
    Progress:
      properties:
        fraction:
          type: number
          maximum: 1.0
          minimum: 0.0
          title: Fraction
        stage:
          type: string
          title: Stage
      type: object
      required:
      - fraction
      - stage
      title: Progress
    RecordPage:
      properties:
        items:
          items:
            $ref: '#/components/schemas/RecordSummary'
          type: array
          title: Items
        next_page_token:
          anyOf:
          - type: string
          - type: 'null'
          title: Next Page Token
          description: Pass as page_token for the next page; absent at the end.
      type: object
      required:
      - items
      title: RecordPage
    RecordSummary:
      properties:
        id:
          type: string
          title: Id
        name:
          anyOf:
          - type: string
          - type: 'null'
          title: Name
        n_samples:
          type: integer
          title: N Samples
        dt:
          type: number
          title: Dt
          description: Sample time in seconds.
        t0:
          type: number
          title: T0
          description: Time of the first sample in seconds.
        duration_s:
          type: number
          title: Duration S
        channels:
          items:
            $ref: '#/components/schemas/ChannelSummary'
          type: array
          title: Channels
        metadata:
          additionalProperties: true
          type: object
          title: Metadata
        source_format:
          type: string
          enum:
          - json
          - csv
          - mcap
          - mat
          - tdms
          - mdf
          - parquet
          - arrow
          - generated
          title: Source Format
          description: 'How the record arrived: an upload''s format, or generated by the service (GET /v1/signals/prbs?store=true).'
        resampled:
          type: boolean
          title: Resampled
          description: True if non-uniform timestamps were interpolated (resample=linear).
          default: false
        created_at:
          type: string
          title: Created At
        links:
          additionalProperties:
            type: string
          type: object
          title: Links
      type: object
      required:
      - id
      - n_samples
      - dt
      - t0
      - duration_s
      - channels
      - source_format
      - created_at
      title: RecordSummary
    ValidationSpec:
      properties:
        fraction:
          anyOf:
          - type: number
            exclusiveMaximum: 1.0
            exclusiveMinimum: 0.0
          - type: 'null'
          title: Fraction
          description: Share of the record, at its end, kept for validation (estimation on the rest).
        start_time:
          anyOf:
          - type: number
          - type: 'null'
          title: Start Time
          description: Record time (s) where the validation part starts (estimation before it).
        horizon:
          type: integer
          maximum: 10000.0
          minimum: 1.0
          title: Horizon
          description: k of the k-step-ahead prediction fit.
          default: 1
      additionalProperties: false
      type: object
      title: ValidationSpec
      description: 'The validation part of a job: a split of the job''s record, or (with ``validation_record_id``) the

        horizon of the k-step prediction fit on another record.'
    WebhookSecretView:
      properties:
        tenant:
          type: string
          title: Tenant
          description: The tenant whose deliveries this secret signs.
        secret:
          type: string
          title: Secret
          description: The HMAC-SHA256 key of the X-Sysid-Signature header.
        created_at:
          anyOf:
          - type: string
          - type: 'null'
          title: Created At
          description: 'When it was generated (null: configured).'
        source:
          type: string
          enum:
          - generated
          - configured
          title: Source
          description: generated by the service, or the default tenant's SYSID_WEBHOOK_SECRET.
      type: object
      required:
      - tenant
      - secret
      - source
      title: WebhookSecretView
    FieldError:
      additionalProperties: true
      description: 'One field-level error: where (``loc``), what (``msg``), which rule (``type``).'
      properties:
        loc:
          items:
            anyOf:
            - type: string
            - type: integer
          title: Loc
          type: array
        msg:
          title: Msg
          type: string
        type:
          default: value_error
          title: Type
          type: string
      required:
      - msg
      title: FieldError
      type: object
    Problem:
      additionalProperties: true
      description: An RFC 9457 problem document.
      properties:
        type:
          default: about:blank
          description: URI identifying the problem type.
          title: Type
          type: string
        title:
          description: Short summary, fixed per type.
          title: Title
          type: string
        status:
          description: HTTP status code.
          title: Status
          type: integer
        detail:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          description: What went wrong in this occurrence, for a person.
          title: Detail
        instance:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          title: Instance
        errors:
          anyOf:
          - items:
              $ref: '#/components/schemas/FieldError'
            type: array
          - type: 'null'
          default: null
          description: Field-level errors (validation).
          title: Errors
        error_id:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          description: 'Server errors: the id the details were logged under.'
          title: Error Id
      required:
      - title
      - status
      title: Problem
      type: object
    RecordData:
      properties:
        name:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          title: Name
        dt:
          title: Dt
          type: number
        t0:
          title: T0
          type: number
        channels:
          additionalProperties:
            items:
              type: number
            type: array
          title: Channels
          type: object
        units:
          additionalProperties:
            type: string
          title: Units
          type: object
        metadata:
          additionalProperties: true
          title: Metadata
          type: object
      required:
      - dt
      - t0
      - channels
      title: RecordData
      type: object
  securitySchemes:
    HTTPBearer:
      type: http
      description: 'An API key as a bearer token: `Authorization: Bearer <key>`. Required when the server is configured with
        `SYSID_API_KEYS`.'
      scheme: bearer
    APIKeyHeader:
      type: apiKey
      description: The same API key in the `X-API-Key` header (an alternative to the bearer token).
      in: header
      name: X-API-Key
tags:
- name: records
  description: Input/output records.
- name: jobs
  description: Identification jobs, results and curves.
- name: kinds
  description: Job kinds and their parameters.
- name: webhooks
  description: The tenant's webhook secret.
- name: health
  description: Liveness and readiness.
